"""Safe adoption of gains (issue 13): a gain that the data show to destabilize the loop is not
adopted, and the admissibility test of policy iteration and the hybrid, one test for both.

What the data can show, per episode and iteration (no model involved):

  * the running gain's loop grows its own signals beyond :func:`hold_limit` times over one piece
    of its behaviour (restarted from x0 every few rows): its spectral radius, fitted from that
    behaviour (:func:`loop_radius`), to the piece's steps (value iteration, hybrid, policy
    iteration): that gain destabilizes the loop. Not the size of the signals: a stable gain
    tracking a set point from rest grows them 10-900x while it settles (issue 20). Only where
    the data do not resolve the loop do the signals' size (beyond the bound times their initial
    size) decide, and then a determined loop that does not grow clears them;
  * the new kernel's ``H_uu`` is not positive definite (value iteration, hybrid): its greedy
    gain minimizes nothing, the update is noise;
  * the evaluated kernel of the running gain fails :func:`admissible_kernel` (policy iteration):
    the running gain is not admissible.

Where that happens and a safe kernel is known (one whose gain ran a whole iteration within the
bound; for policy iteration: whose evaluation passed the test), the update is not adopted: the
learner backs off halfway towards the last safe kernel (value iteration, hybrid: in H, the gain
its greedy one, or halfway in K where the safe kernel has no gain of its own, the zero H^0;
policy iteration: in K, its H the safe gain's evaluation), at most
:data:`MAX_BACKTRACKS` times in a row, after which it holds the safe one. The next iteration
collects fresh data under the backed-off gain. Relaxed value iteration ``H <- H + a (T H - H)``
still converges for any ``a`` in (0, 1] (T is a gamma-contraction), so backing off costs
iterations, not the limit. An episode whose last update was held and that did not converge
ends ``held_gain``; without a safe kernel to go back to (the initial gain itself), the old
verdicts stay (``diverged``, ``not_admissible``).

The admissibility test (:func:`admissible_kernel`). The Q-kernel of an admissible (discounted
stable) policy is positive semidefinite; the least squares solution for a policy that is not
is indefinite with a negative eigenvalue comparable to the positive ones. On exact data a
relative floor of :data:`ADMISSIBLE_RTOL` separates the two. On noisy data the structural zero
eigenvalues of the kernel (the directions of zp the state does not depend on) scatter around
zero by the estimation error, so the smallest eigenvalue is compared with its own standard
error from the least squares (:func:`eigenvalue_error`): admissible where ``lambda_min >=
-(ADMISSIBLE_RTOL lambda_max + ADMISSIBLE_SIGMAS se(lambda_min))``, the margin is at most
``ADMISSIBLE_MAX_SLACK lambda_max`` (an evaluation less precise shows nothing) and ``H_uu`` is
positive definite beyond the floor. The standard error shrinks as 1/sqrt(rows); a bias of the estimator
that does not (errors in variables) eventually exceeds it, which is what a noise-consistent
estimator removes.
"""

from __future__ import annotations

import math

import torch

from ..system.eigen import spectral_radius
from .features import greedy_gain, kernel_to_theta, quadratic_features

__all__ = ["ADMISSIBLE_RTOL", "ADMISSIBLE_SIGMAS", "ADMISSIBLE_MAX_SLACK", "MAX_BACKTRACKS", "eigenvalue_error",
           "admissible_kernel", "positive_definite", "SafeGain", "growth_reason", "hold_limit", "HOLD_GROWTH",
           "NOT_PD_REASON", "LOOP_RTOL", "LOOP_COND", "LOOP_RESIDUAL", "loop_radius", "loop_growth",
           "loop_growth_reason"]

# A learned kernel counts as indefinite when its smallest eigenvalue is below -ADMISSIBLE_RTOL
# times its largest (beyond the statistical margin): far below what float64 least squares leaves
# on exact data (about 1e-12 relative) and far above it for the kernel of a destabilizing policy.
ADMISSIBLE_RTOL = 1e-6
# Standard errors of the smallest eigenvalue a noisy kernel may lie below zero, between the two
# kinds of error measured on the paper's plant at gamma 0.9: admissible gains lay within 4 of
# them (measurement noise 1e-4..1e-2, 400..4000 rows), while the decided evaluations of a gain
# with sqrt(gamma) radius > 1 lay 4.9 and more below zero (noise 1e-3, 2000 rows, 3 seeds of 8
# episodes; at 6 one of them passed). tests/learning/test_safety.py.
ADMISSIBLE_SIGMAS = 4.5
# The statistical margin is capped at this fraction of lambda_max: an evaluation whose smallest
# eigenvalue is uncertain by more cannot show that the gain is admissible (safety needs positive
# evidence), and no estimation noise in a usable evaluation reaches that far below zero.
ADMISSIBLE_MAX_SLACK = 0.25
# Growth over one restarted piece of behaviour beyond which a gain counts as unsafe: of the loop
# itself (radius^steps, :func:`loop_radius`), so a loop of radius below HOLD_GROWTH^(1/steps)
# (1.29 over 9 steps) passes, as value iteration needs on open-loop unstable plants from K = 0;
# where the loop is not resolved, of the signals (max|z| over its size after the warm-up).
# Measured for the latter on the paper's plant at gamma 0.9, noise 1e-3 (the configuration of
# test_noise_1e3_at_gamma09_..., value iteration, seed 0, growth of each iteration's rows against
# the closed-loop radius of the gain that ran): stabilizing gains 1 to 4, radius 1.06 to 1.4: 4
# to 18 (so a mildly unstable gain can pass), radius 2.7 to 4: 300 to 4e4; a set point from rest
# (studies/physical_plants.py): stable gains up to 900 (tests/learning/test_safety.py).
HOLD_GROWTH = 10.0
# Consecutive halvings towards the last safe kernel before holding it.
MAX_BACKTRACKS = 6
# Directions of the (column-scaled) behaviour windows below LOOP_RTOL s_max count as not visited
# by the data: the loop radius is taken on the subspace the windows span (with a redundant
# window, pN > n, the consistent windows are a proper subspace, invariant under the loop). Real
# directions of fast-sampled plants lie far down (the aircraft pitch at T 10 ms: 1e-9 s_max;
# cutting it leaves a subspace that is not invariant: radius 0.9865 for a loop of 0.9985303,
# kept: 0.9985304), rounding near eps: the cut-off sits between.
LOOP_RTOL = 1e-12
# Condition number of the visited (column-scaled) registers up to which the loop radius counts
# as resolved; beyond it (the default learner.cond_limit) the fit resolves nothing. Measured
# under K* and K = 0 (studies/physical_plants.py's plants and the paper's): the aircraft pitch
# sampled at 10 ms has 1e9 and its radius 0.9985304 came out 0.9985304 (3e-8 off), the others
# (cond 2 to 1e5) to 1e-9.
LOOP_COND = 1e12
# Relative residual of the output fit up to which the loop counts as resolved: exact data fit to
# rounding (1e-14 and below on the physical plants), measurement noise leaves about its own size
# relative to the signals, and with noise in the regressors the fit is biased (measured: noise
# 0.1 of the reference, tests/system/test_noise.py, a destabilizing gain cleared, then diverged).
LOOP_RESIDUAL = 1e-8


def eigenvalue_error(Phi: torch.Tensor, Y: torch.Tensor, H: torch.Tensor, rank: torch.Tensor | None = None
                     ) -> torch.Tensor:
    """Standard error ``(batch,)`` of the smallest eigenvalue of a least-squares kernel.

    ``Phi (batch, rows, f)``, ``Y (batch, rows)``: the rows it was solved from; ``H (batch, l,
    l)``: the solution; ``rank (batch,)``: directions the solve determined (None: all). With the
    residual variance ``s^2 = |Y - Phi theta|^2 / (rows - rank)`` and the eigenvector v of
    lambda_min, ``lambda_min = c' theta`` with ``c = zbar(v)`` (the quadratic features of v), so
    ``se = s |(Phi'Phi)^+^(1/2) c|`` on the determined directions (column-scaled SVD). 0 where
    rows <= rank; NaN where H or the rows are not finite (data that blew up decide nothing).
    """
    batch, rows, f = Phi.shape
    finite = torch.isfinite(Phi).flatten(1).all(-1) & torch.isfinite(Y).all(-1)        # (batch,)
    Phi = torch.where(finite.reshape(-1, 1, 1), Phi, torch.zeros_like(Phi))
    Y = torch.where(finite.reshape(-1, 1), Y, torch.zeros_like(Y))
    theta = kernel_to_theta(H)
    resid = Y - (Phi * theta.unsqueeze(1)).sum(-1)
    rank = torch.full((batch,), f, dtype=torch.long, device=Phi.device) if rank is None else rank.to(Phi.device)
    dof = (rows - rank).clamp_min(1).to(Phi.dtype)
    s2 = torch.where(rank < rows, resid.pow(2).sum(-1) / dof, torch.zeros_like(dof))
    col = Phi.norm(dim=1).clamp_min(torch.finfo(Phi.dtype).tiny)              # (batch, f)
    _, S, Vh = torch.linalg.svd(Phi / col.unsqueeze(1), full_matrices=False)
    keep = torch.arange(f, device=Phi.device).unsqueeze(0) < rank.unsqueeze(1)
    inv = torch.where(keep, 1.0 / S.clamp_min(torch.finfo(Phi.dtype).tiny), torch.zeros_like(S))
    _, V = torch.linalg.eigh(torch.nan_to_num(H))
    c = quadratic_features(V[..., 0].unsqueeze(1))[:, 0] / col              # in scaled coordinates
    se = (s2 * (inv * (Vh @ c.unsqueeze(-1)).squeeze(-1)).pow(2).sum(-1)).sqrt()
    return torch.where(finite, se, torch.full_like(se, float("nan")))


def positive_definite(M: torch.Tensor, rtol: float = 0.0, scale: torch.Tensor | None = None) -> torch.Tensor:
    """``(batch,)``: finite and ``lambda_min(M) > rtol scale`` (``scale`` default 0)."""
    finite = torch.isfinite(M).flatten(1).all(-1)
    safe = torch.where(finite.reshape(-1, 1, 1), M, torch.eye(M.shape[-1], dtype=M.dtype, device=M.device))
    low = torch.linalg.eigvalsh(0.5 * (safe + safe.mT))[:, 0]
    bound = 0.0 if scale is None else rtol * scale
    return finite & (low > bound)


def admissible_kernel(H: torch.Tensor, res, null, ninputs: int, se: torch.Tensor | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """The data-side test on an evaluated kernel ``H (batch, l, l)`` and its least squares
    ``res`` (an LstsqResult; ``null``: its NullSpace or None), the one test of policy iteration
    and the hybrid.

    Returns ``admissible (batch,)`` bool and ``margin (batch,)`` = lambda_min(H) / lambda_max(H)
    (NaN where H is not finite). Admissible: finite, the gain determined by the data, lambda_min
    >= -(ADMISSIBLE_RTOL lambda_max + ADMISSIBLE_SIGMAS se) (``se (batch,)``: the standard error
    of lambda_min, :func:`eigenvalue_error`; None: exact data) with ``ADMISSIBLE_SIGMAS se <=
    ADMISSIBLE_MAX_SLACK lambda_max`` (precise enough to decide) and lambda_min(H_uu) >
    ADMISSIBLE_RTOL lambda_max.
    """
    finite = res.finite & torch.isfinite(H).flatten(1).all(-1)
    Hs = torch.where(finite.reshape(-1, 1, 1), H, torch.eye(H.shape[-1], dtype=H.dtype, device=H.device))
    eig = torch.linalg.eigvalsh(Hs)                                   # ascending, (batch, l)
    top = eig[:, -1]
    slack = ADMISSIBLE_RTOL * top
    decided = torch.ones_like(finite)
    if se is not None:
        stat = ADMISSIBLE_SIGMAS * torch.nan_to_num(se.to(top), nan=math.inf)
        decided = stat <= ADMISSIBLE_MAX_SLACK * top
        slack = slack + stat
    ok = finite & decided & (top > 0) & (eig[:, 0] >= -slack) & positive_definite(Hs[:, -ninputs:, -ninputs:],
                                                                        ADMISSIBLE_RTOL, top)
    if null is not None:
        ok = ok & null.gain_determined.to(ok.device)
    margin = torch.where(finite, eig[:, 0] / top, torch.full_like(top, float("nan")))
    return ok, margin


class SafeGain:
    """Per episode: the last safe kernel ``H (batch, l, l)`` and gain ``K (batch, m, nzp)``,
    whether one is ``known``, and what was held: ``count`` (updates not adopted), ``streak``
    (in a row, now), ``last`` (the last active iteration's update was held), ``iteration`` (the
    last one held, 0: never) and ``reason`` (what the data showed then)."""

    _TENSORS = ("H", "K", "known", "count", "streak", "last", "iteration")

    def __init__(self, H: torch.Tensor, K: torch.Tensor):
        batch = H.shape[0]
        self.H, self.K = H.clone(), K.clone()
        self.known = torch.zeros(batch, dtype=torch.bool, device=H.device)
        self.count = torch.zeros(batch, dtype=torch.long)
        self.streak = torch.zeros(batch, dtype=torch.long)
        self.last = torch.zeros(batch, dtype=torch.bool)
        self.iteration = torch.zeros(batch, dtype=torch.long)
        self.reason = [""] * batch

    def keep(self, mask: torch.Tensor, H: torch.Tensor, K: torch.Tensor) -> None:
        """``H``, ``K`` are safe where ``mask (batch,)``."""
        m = mask.to(self.H.device)
        self.H = torch.where(m.reshape(-1, 1, 1), H, self.H)
        self.K = torch.where(m.reshape(-1, 1, 1), K, self.K)
        self.known = self.known | m

    def held(self, active: torch.Tensor, mask: torch.Tensor, iteration: int, reasons: dict) -> torch.Tensor:
        """Record this iteration: ``mask`` held among the ``active`` episodes, ``reasons``: a text
        per episode index. Returns the back-off fraction ``(batch,)`` towards the safe kernel: 1/2
        per hold in a row, 0 (the safe kernel itself) after :data:`MAX_BACKTRACKS`."""
        act, m = active.cpu(), mask.cpu()
        self.count += m.long()
        self.streak = torch.where(m, self.streak + 1, torch.where(act, torch.zeros_like(self.streak), self.streak))
        self.last = torch.where(act, m, self.last)
        self.iteration = torch.where(m, torch.full_like(self.iteration, iteration), self.iteration)
        for b, text in reasons.items():
            self.reason[b] = text
        return torch.where(self.streak > MAX_BACKTRACKS, torch.zeros(m.shape, dtype=torch.float64),
                           torch.full(m.shape, 0.5, dtype=torch.float64))

    @staticmethod
    def back_off(mask: torch.Tensor, X: torch.Tensor, X_safe: torch.Tensor, fraction: torch.Tensor) -> torch.Tensor:
        """``X_safe + fraction (X - X_safe)`` where ``mask``, else ``X`` (batch first)."""
        shape = (-1,) + (1,) * (X.dim() - 1)
        f = fraction.to(X).reshape(shape)
        return torch.where(mask.to(X.device).reshape(shape), X_safe + f * (X - X_safe), X)

    def kernel_back_off(self, mask: torch.Tensor, H: torch.Tensor, K: torch.Tensor, fraction: torch.Tensor,
                        ninputs: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Value iteration's back-off of the learner's ``H``, ``K`` where ``mask``: H halfway
        (``fraction``) to the safe kernel and its greedy gain; the safe kernel and gain
        themselves at fraction 0, or where the halfway kernel's H_uu is not positive definite
        (its greedy gain would be no minimizer, or none). Where the safe kernel has no gain of
        its own (its H_uu not positive definite: the zero H^0 whose K^0 ran), halfway in H is
        only H scaled, whose greedy gain is the running one: there K goes halfway to the safe
        gain instead (measured: benchmarks/noise_reuse.py's unstable episode ran the same gain
        for the 6 back-offs in a row before reaching the safe one). Elsewhere ``H``, ``K``
        unchanged."""
        current = K
        Hb = self.back_off(mask, H, self.H, fraction)
        K = greedy_gain(Hb, ninputs)
        gainless = ~positive_definite(self.H[:, -ninputs:, -ninputs:])
        K = torch.where(gainless.reshape(-1, 1, 1), self.back_off(mask, current, self.K, fraction), K)
        usable = positive_definite(Hb[:, -ninputs:, -ninputs:]) & torch.isfinite(K).flatten(1).all(-1)
        at_safe = ((fraction == 0).to(mask.device) | ~usable) & mask
        Hb = torch.where(at_safe.reshape(-1, 1, 1), self.H, Hb)
        return Hb, torch.where(at_safe.reshape(-1, 1, 1), self.K, torch.where(mask.reshape(-1, 1, 1), K, current))

    def note(self, b: int) -> str:
        """A clause on what was held in episode ``b`` ('' if nothing)."""
        n = int(self.count[b])
        if not n:
            return ""
        return (f"{n} update(s) not adopted because the data showed the gain unsafe (last in iteration "
                f"{int(self.iteration[b])}: {self.reason[b]})")

    def state_dict(self) -> dict:
        return {**{k: getattr(self, k).clone() for k in self._TENSORS}, "reason": list(self.reason)}

    def load_state_dict(self, sd: dict) -> None:
        for k in self._TENSORS:
            setattr(self, k, sd[k].clone())
        self.reason = list(sd["reason"])


def hold_limit(divergence_limit: float) -> float:
    """The growth beyond which a gain's data show it unsafe: HOLD_GROWTH, or the divergence
    limit where that is smaller."""
    return min(HOLD_GROWTH, float(divergence_limit))


def growth_reason(growth: float, limit: float) -> str:
    """The reason of a hold for signals that grew ``growth`` times (bound ``limit``)."""
    return (f"the behaviour signals under the running gain grew to {growth:.3g} times their initial size "
            f"(hold bound {limit:g})")


NOT_PD_REASON = "H_uu of the new kernel is not positive definite, so its greedy gain minimizes nothing"


def _window_loop(c: torch.Tensor, K: torch.Tensor, window: int, ninputs: int) -> torch.Tensor:
    """The loop's map of the input/output registers ``[ubar; ybar]`` under ``u = -K zp`` (the
    reference and the probing left out): ``G (batch, d, d)``, d = N(m + p). ``c (batch, p, d)``
    predicts the newest output from the registers; ``K (batch, m, nzp)``, its first d columns."""
    batch, p, d = c.shape
    N, m = window, ninputs
    nu = N * m
    G = c.new_zeros(batch, d, d)
    G[:, :m] = -K[..., :d]                                          # u[k] = -K zp[k]
    G[:, m:nu, :nu - m] = torch.eye(nu - m, dtype=c.dtype, device=c.device)
    G[:, nu:nu + p] = c                                             # y[k] = c [ubar; ybar]
    G[:, nu + p:, nu:d - p] = torch.eye(d - nu - p, dtype=c.dtype, device=c.device)
    return G


def _fitted_radius(X: torch.Tensor, Y: torch.Tensor, K: torch.Tensor, window: int, ninputs: int
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`loop_radius` from registers ``X (batch, pairs, d)`` and the outputs ``Y (batch,
    pairs, p)`` that followed them (finite): ``radius (batch,)``, the visited rank, the
    condition number of the visited part of the column-scaled registers and the fit's relative
    residual |Y - fit| / |Y|."""
    tiny = torch.finfo(X.dtype).tiny
    col = X.norm(dim=1).clamp_min(tiny)                             # (batch, d)
    U, S, Vh = torch.linalg.svd(X / col.unsqueeze(1), full_matrices=False)
    keep = S > LOOP_RTOL * S[:, :1]
    inv = torch.where(keep, 1.0 / S.clamp_min(tiny), torch.zeros_like(S))
    c_s = ((Vh.mT * inv.unsqueeze(1)) @ (U.mT @ Y)).mT              # min norm: y = c_s (x / col)
    resid = (Y - (X / col.unsqueeze(1)) @ c_s.mT).flatten(1).norm(dim=-1) / Y.flatten(1).norm(dim=-1).clamp_min(tiny)
    G = _window_loop(c_s / col.unsqueeze(1), torch.nan_to_num(K), window, ninputs)
    Gs = G * col.unsqueeze(1) / col.unsqueeze(-1)                   # in the coordinates x / col
    V = Vh.mT * keep.unsqueeze(1)                                   # the visited directions
    radius = spectral_radius(V.mT @ Gs @ V)     # zero columns add zeros
    low = torch.where(keep, S, torch.full_like(S, math.inf)).amin(-1)
    return radius, keep.sum(-1), S[:, 0] / low.clamp_min(tiny), resid


def loop_radius(z: torch.Tensor, K: torch.Tensor, window: int, ninputs: int, noutputs: int,
                lengths: list[int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The spectral radius of the running gain's loop, as its own behaviour shows it.

    ``z (batch, rows, l)``: the behaviour rows under ``K (batch, m, nzp)``, in pieces of
    consecutive steps of ``lengths`` rows (restarts between them). Within a piece the next row's
    newest output y[k] follows row k; with N at least the observability index y[k] is a linear
    function of the registers [ubar; ybar] (Lemma 1), fitted by least squares. The loop's map of
    the registers (:func:`_window_loop`) is then known, and its eigenvalues on the subspace the
    windows span (column-scaled, :data:`LOOP_RTOL`) are the closed loop's: the reference-driven
    response and the transient from rest do not enter, only the loop's own rate of growth.

    Returns ``radius (batch,)``, ``determined (batch,)``: finite data with at least as many
    pairs as visited directions (elsewhere radius is NaN), and ``resolved (batch,)``: the visited
    registers are conditioned within :data:`LOOP_COND` and the outputs fit them to
    :data:`LOOP_RESIDUAL` (noisy data do not: the regressors are noisy too, which biases the fit;
    there the size of the signals decides, :meth:`~.value_iteration.MultistepQLearner.grew`)."""
    N, m, p = window, ninputs, noutputs
    d = N * (m + p)
    starts = [sum(lengths[:i]) for i in range(len(lengths))]
    pairs = torch.tensor([r for f, n in zip(starts, lengths) for r in range(f, f + n - 1)],
                         dtype=torch.long, device=z.device)
    X = z[:, pairs, :d]                                             # registers at k
    Y = z[:, pairs + 1, N * m:N * m + p]                            # y[k], newest in the next row
    finite = torch.isfinite(X).flatten(1).all(-1) & torch.isfinite(Y).flatten(1).all(-1)
    X = torch.where(finite.reshape(-1, 1, 1), X, torch.zeros_like(X))
    Y = torch.where(finite.reshape(-1, 1, 1), Y, torch.zeros_like(Y))
    radius, rank, cond, resid = _fitted_radius(X, Y, K, N, m)
    determined = finite & (rank > 0) & (len(pairs) >= rank)
    # a radius no eigenvalue routine resolved (NaN, system/eigen.py) shows nothing: not resolved
    resolved = determined & (cond <= LOOP_COND) & (resid <= LOOP_RESIDUAL) & torch.isfinite(radius)
    nan = torch.full_like(radius, float("nan"))
    return torch.where(determined, radius, nan), determined, resolved


def loop_growth(radius: torch.Tensor, steps: int) -> torch.Tensor:
    """What the loop of spectral radius ``radius (batch,)`` grows its own signals by over a piece of
    ``steps`` behaviour steps (below 1: it shrinks them, whatever the transient from rest)."""
    return radius.double() ** steps


def loop_growth_reason(growth: float, radius: float, steps: int, limit: float) -> str:
    """The reason of a hold for signals that grew ``growth`` times under a loop of ``radius``
    whose own growth over ``steps`` passed ``limit``."""
    return (f"the behaviour signals under the running gain grew to {growth:.3g} times their initial size, and "
            f"its loop, as those data show it, has spectral radius {radius:.4g}: it grows its own signals "
            f"{float(loop_growth(torch.tensor(radius), steps)):.3g} times over a piece of {steps} steps "
            f"(hold bound {limit:g})")
