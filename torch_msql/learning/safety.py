"""Safe adoption of gains (issue 13): a gain that the data show to destabilize the loop is not
adopted, and the admissibility test of policy iteration and the hybrid, one test for both.

What the data can show, per episode and iteration (no model involved):

  * the behaviour signals under the running gain (restarted from x0 every few rows) grew beyond
    :func:`hold_limit` times their initial size (value iteration, hybrid, policy iteration):
    that gain destabilizes the loop;
  * the new kernel's ``H_uu`` is not positive definite (value iteration, hybrid): its greedy
    gain minimizes nothing, the update is noise;
  * the evaluated kernel of the running gain fails :func:`admissible_kernel` (policy iteration):
    the running gain is not admissible.

Where that happens and a safe kernel is known (one whose gain ran a whole iteration within the
bound; for policy iteration: whose evaluation passed the test), the update is not adopted: the
learner backs off halfway towards the last safe kernel (value iteration, hybrid: in H, the gain
its greedy one; policy iteration: in K, its H the safe gain's evaluation), at most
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

from .features import greedy_gain, kernel_to_theta, quadratic_features

__all__ = ["ADMISSIBLE_RTOL", "ADMISSIBLE_SIGMAS", "ADMISSIBLE_MAX_SLACK", "MAX_BACKTRACKS", "eigenvalue_error",
           "admissible_kernel", "positive_definite", "SafeGain", "growth_reason", "hold_limit", "HOLD_GROWTH",
           "NOT_PD_REASON"]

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
# Growth of the restarted behaviour (max|z| over its size after the warm-up) beyond which a gain
# counts as unsafe. Measured on the paper's plant at gamma 0.9, noise 1e-3 (the configuration of
# test_noise_1e3_at_gamma09_..., value iteration, seed 0, growth of each iteration's rows against
# the closed-loop radius of the gain that ran): stabilizing gains 1 to 4, radius 1.06 to 1.4: 4
# to 18 (so a mildly unstable gain can pass), radius 2.7 to 4: 300 to 4e4.
HOLD_GROWTH = 10.0
# Consecutive halvings towards the last safe kernel before holding it.
MAX_BACKTRACKS = 6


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
        (its greedy gain would be no minimizer, or none). Elsewhere ``H``, ``K`` unchanged."""
        current = K
        Hb = self.back_off(mask, H, self.H, fraction)
        K = greedy_gain(Hb, ninputs)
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
