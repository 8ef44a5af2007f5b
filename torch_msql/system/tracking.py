"""How well a gain tracks: the steady-state RMS(e)/RMS(r) of its loop around the true plant.

Both formulations close a linear loop ``X[k+1] = G X[k]`` whose state holds the reference's w,
with ``e = Ee X`` and ``r = Er X``:

  * lqt: the problem's own loop, ``X = [x; ubar; ybar; wbar; w]`` (:func:`.fused.closed_loop`),
    from the warm start;
  * servo: the true plant, the servo controller (:func:`.servo.servo_controller`, its internal
    model inside) and the reference, ``X = [x; controller state; w]``, plant at x0 and
    controller at rest.

The transient decays as ``rho^k`` with rho the spectral radius of the loop without the
reference's modes; the ratio is taken over ``[a, a + M)`` with ``rho^a <= TRANSIENT`` and M a
hundred periods of the reference's slowest oscillation (at least ``MIN_AVERAGE`` steps). What is
left there is the steady state ``e = E w`` (:func:`_steady_error_map`, a Sylvester equation), so
the sums of |e|^2 and |r|^2 over the window are quadratic forms in the reference's own q states,
with the window's Gramian by doubling (:func:`_reference_sums`); an episode whose steady-state
map cannot be solved takes the samples of its whole loop (:func:`_tail_sums`, BLOCK x COLUMNS
samples per product). A reference without states (q = 0) leaves nothing to track: ratio 0.
A loop that does not settle (rho >= 1) has ratio Inf. Uses the model: measurement only.
"""

from __future__ import annotations

import math

import torch

from .eigen import eigvals, spectral_radius
from .evaluation import closed_loop_radius, gramian, warm_start
from .fused import closed_loop, flatten_state, fusable
from .problem import TrackingProblem
from .servo import servo_controller

__all__ = ["tracking_ratio", "tracking_trajectory", "plot_steps", "servo_loop", "TRANSIENT", "MIN_AVERAGE",
           "LQT_TRACKS"]

# What is left of the transient where the averaging starts (relative to the start).
TRANSIENT = 1e-12
MIN_AVERAGE = 4096
# Steps at most of the transient (the matrix power costs log2 of them) and of the average.
MAX_STEPS = 2 ** 26
MAX_AVERAGE = 2 ** 20
# Samples of the average computed per product: BLOCK steps of COLUMNS stretches side by side.
BLOCK = 64                  # a power of two: G^BLOCK by squaring
COLUMNS = 32
# The steady-state RMS(e)/RMS(r) above which the discounted optimum "does not track" (issue 19).
LQT_TRACKS = 0.05


def _average_steps(F: torch.Tensor) -> int:
    """A hundred periods of the slowest oscillation of ``F (batch, q, q)`` (MIN_AVERAGE at least)."""
    return int(_episode_average_steps(F).max())


def _episode_average_steps(F: torch.Tensor) -> torch.Tensor:
    """:func:`_average_steps` of each episode alone ``(batch,)``, so that an episode's ratio does not
    depend on the others in its batch (a shard equals the whole sweep bit for bit): one batched
    ``eigvals`` (LAPACK's geev on each matrix, as alone), then the slowest angle per episode."""
    batch = F.shape[0]
    if F.shape[-1]:
        angles = eigvals(F).angle().abs().double().cpu()                # (batch, q)
        slowest = torch.where(angles > 1e-12, angles, math.inf).amin(-1)
        period = torch.where(torch.isfinite(slowest), 2 * math.pi / slowest, 1.0)
    else:                                         # no reference state: one sample's "period"
        period = torch.ones(batch, dtype=torch.float64)
    return torch.round(100 * period).clamp(MIN_AVERAGE, MAX_AVERAGE).long()          # whole periods


def _power_times(G: torch.Tensor, X: torch.Tensor, exponents: torch.Tensor) -> torch.Tensor:
    """``G^a X`` for each episode's own ``a`` (``exponents (batch,)``), by binary powering."""
    out, P, e = X, G, exponents.to(G.device).clone()
    while bool((e > 0).any()):
        bit = (e & 1).bool().reshape(-1, 1, 1)
        out = torch.where(bit, P @ out, out)
        e = e >> 1
        if bool((e > 0).any()):
            P = P @ P
    return out


def servo_loop(problem: TrackingProblem, K: torch.Tensor):
    """``(G (batch, D, D), Ee (batch, p, D), Er (batch, p, D), X0 (batch, D), transient (batch, D', D'))``
    of the true plant under the servo controller of ``K (batch, m, (m + p) N)``; ``transient`` is
    the loop without the reference (plant and controller)."""
    sp = problem.servo
    A, B, C = (M.expand(problem.batch, -1, -1) for M in (sp.plant.A, sp.plant.B, sp.plant.C))
    F, Cr, w0 = sp.exo.F, sp.exo.Cr, sp.exo.w0
    Ac, Bc, Cc = servo_controller(K, problem.window, sp.model.a, Cr)
    batch, n, p, q, S = A.shape[0], A.shape[-1], C.shape[-2], F.shape[-1], Ac.shape[-1]
    like = dict(dtype=A.dtype, device=A.device)
    D = n + S + q
    G = torch.zeros(batch, D, D, **like)
    G[:, :n, :n], G[:, :n, n:n + S] = A, B @ Cc
    G[:, n:n + S, :n], G[:, n:n + S, n:n + S], G[:, n:n + S, n + S:] = Bc[..., :p] @ C, Ac, Bc[..., p:]
    G[:, n + S:, n + S:] = F
    Ee, Er = torch.zeros(batch, p, D, **like), torch.zeros(batch, p, D, **like)
    Ee[:, :, :n], Ee[:, :, n + S:], Er[:, :, n + S:] = C, -Cr, Cr
    X0 = torch.cat([sp.x0, torch.zeros(batch, S, **like), w0], -1)
    return G, Ee, Er, X0, G[:, :n + S, :n + S]


def _lqt_loop(problem: TrackingProblem, K: torch.Tensor):
    G, parts = closed_loop(problem, K)
    q, D = problem.exo.nstates, G.shape[-1]
    Er = torch.zeros(problem.batch, problem.plant.noutputs, D, dtype=G.dtype, device=G.device)
    Er[:, :, D - q:] = problem.exo.Cr
    return G, parts.Ce, Er, flatten_state(warm_start(problem)), None


def _aligned(G, Ee, Er, X0):
    """The loop padded with zero states to a multiple of 8 doubles (64 bytes), so that every
    episode's blocks are alike at any position in any batch: BLAS rounds differently on
    differently aligned blocks, and a shard's ratio must equal the whole batch's bit for bit
    (as :class:`.fused.FusedLoop` and the least squares are padded)."""
    D = G.shape[-1]
    pad = -(-D // 8) * 8 - D
    if pad == 0:
        return G, Ee, Er, X0
    F = torch.nn.functional.pad
    return F(G, (0, pad, 0, pad)), F(Ee, (0, pad)), F(Er, (0, pad)), F(X0, (0, pad))


def _tail_sums(G: torch.Tensor, M: torch.Tensor, X: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """``sum_{k<count} |M G^k X|^2`` ``(batch,)`` for ``M (batch, p, D)``, ``X (batch, D, 1)`` and
    each episode's ``counts (batch,)``, from the samples themselves. Not as a quadratic form of a
    Gramian: a servo loop's e is the small difference of large terms, and the Gramian's rounding
    (eps times its size) would swamp it.

    The count is cut into COLUMNS stretches of ``L = ceil(count / COLUMNS)`` samples that run side
    by side (stretch j starts at ``G^(j L) X``), and each product covers BLOCK samples of every
    stretch (``[M; M G; ...] [X_0 ... X_{COLUMNS-1}]``): one batched product per BLOCK x COLUMNS
    samples rather than per BLOCK. Every length is the episode's own; the products are the
    batch's (a batch of one rounds differently from larger ones: measured, as before this form)."""
    batch, D = G.shape[0], G.shape[-1]
    like = dict(dtype=G.dtype, device=G.device)
    counts = counts.to(G.device)
    length = -(-counts // COLUMNS)                                       # (batch,) samples per stretch
    column = torch.arange(COLUMNS, device=G.device)
    # (batch, COLUMNS): the samples of each stretch (the last may be short, or empty)
    lengths = (counts.unsqueeze(-1) - column * length.unsqueeze(-1)).clamp(0).minimum(length.unsqueeze(-1))
    starts, hop = [X], _power_times(G, torch.eye(D, **like).expand_as(G), length)     # G^L
    for _ in range(COLUMNS - 1):
        starts.append(hop @ starts[-1])
    Xs = torch.cat(starts, -1)                                           # (batch, D, COLUMNS)
    stacked = [M]
    for _ in range(BLOCK - 1):                 # the rows M G^i, a p x D product each
        stacked.append(stacked[-1] @ G)
    block = torch.cat(stacked, -2)                                       # (batch, BLOCK p, D)
    P = G
    for _ in range(BLOCK.bit_length() - 1):    # G^BLOCK by squaring
        P = P @ P
    p = M.shape[-2]
    total = torch.zeros(batch, **like)
    step = torch.arange(BLOCK, device=G.device).reshape(1, BLOCK, 1)
    done, longest = 0, int(length.max())
    while done < longest:
        Y = block @ Xs                                                   # (batch, BLOCK p, COLUMNS)
        valid = done + step < lengths.unsqueeze(1)                       # (batch, BLOCK, COLUMNS)
        samples = Y.reshape(batch, BLOCK, p, COLUMNS).pow(2).sum(2)
        total += torch.where(valid, samples, 0.0).sum((-1, -2))
        Xs, done = P @ Xs, done + BLOCK
    return total


def _steady_error_map(G: torch.Tensor, Ee: torch.Tensor, q: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``E (batch, p, q)`` with ``e = E w`` in the loop's steady state, and ``ok (batch,)``.

    With the loop split as ``X = [a; w]``, ``G = [[Gaa, Gaw], [0, F]]`` (w moves alone) and
    ``Ee = [Ea, Ew]``, the steady state is ``a = V w`` with ``V F = Gaa V + Gaw`` (a Sylvester
    equation, unique where no eigenvalue of F is one of Gaa's: the loop settles, rho < 1), so
    ``E = Ea V + Ew``. Solved as its Kronecker system ``(F' kron I - I kron Gaa) vec V = vec Gaw``,
    padded with an identity to a multiple of 8 unknowns (64-byte blocks: the same numbers at any
    position in a batch); ``ok`` is False where the solution is not finite or leaves a residual
    beyond what rounding explains (those episodes take the sampled average)."""
    batch, D = G.shape[0], G.shape[-1]
    Da = D - q
    Gaa, Gaw, F = G[:, :Da, :Da], G[:, :Da, Da:], G[:, Da:, Da:]
    like = dict(dtype=G.dtype, device=G.device)
    Ia, Iq = torch.eye(Da, **like), torch.eye(q, **like)
    S = (F.transpose(-1, -2)[:, :, None, :, None] * Ia[None, None, :, None, :]
         - Iq[None, :, None, :, None] * Gaa[:, None, :, None, :]).reshape(batch, q * Da, q * Da)
    size = q * Da
    pad = -(-size // 8) * 8 - size
    S = torch.nn.functional.pad(S, (0, pad, 0, pad))
    S[:, size:, size:] = torch.eye(pad, **like)
    rhs = torch.nn.functional.pad(Gaw.transpose(-1, -2).reshape(batch, size), (0, pad))
    vec, info = torch.linalg.solve_ex(S, rhs.unsqueeze(-1))
    V = vec[:, :size, 0].reshape(batch, q, Da).transpose(-1, -2)                     # (batch, Da, q)
    residual = (V @ F - Gaa @ V - Gaw).abs().flatten(1).amax(-1)
    size_of = lambda M: M.abs().flatten(1).amax(-1)                                   # noqa: E731
    bound = 1e3 * size * torch.finfo(G.dtype).eps * (size_of(V) * (size_of(F) + size_of(Gaa)) + size_of(Gaw))
    ok = (info == 0) & torch.isfinite(V).flatten(1).all(-1) & (residual <= bound)
    return Ee[..., :Da] @ V + Ee[..., Da:], ok


def _reference_sums(F: torch.Tensor, maps, w: torch.Tensor, counts: torch.Tensor) -> list[torch.Tensor]:
    """``sum_{k<count} |M F^k w|^2`` ``(batch,)`` for each ``M (batch, p, q)`` of ``maps`` on the
    reference alone (``F (batch, q, q)``, ``w (batch, q)``), as ``w' W w`` with the window's
    Gramian ``W = sum F^k' M'M F^k`` over each episode's own count (:func:`.evaluation.gramian`).
    A quadratic form is safe here: M is already the steady-state map, so no large terms cancel
    in ``M F^k w``."""
    v = w.unsqueeze(-1)
    return [(v.transpose(-1, -2) @ gramian(F, M.transpose(-1, -2) @ M, counts) @ v)[:, 0, 0] for M in maps]


def tracking_ratio(problem: TrackingProblem, K: torch.Tensor) -> torch.Tensor:
    """Steady-state RMS(e)/RMS(r) ``(batch,)`` of ``K (batch, m, nzp)`` (module docstring): the lqt
    problem's own loop, or for a servo problem the true plant under the exported controller. NaN
    where the plant has no model (a plant seen only through reset/step)."""
    with torch.no_grad():
        if problem.servo is None and not fusable(problem):
            return torch.full((problem.batch,), math.nan, dtype=torch.float64)
        if problem.servo is not None:
            G, Ee, Er, X0, inner = servo_loop(problem, K)
            rho = spectral_radius(inner)
            F = problem.servo.exo.F
        else:
            G, Ee, Er, X0, _ = _lqt_loop(problem, K)
            rho = closed_loop_radius(problem, K)
            F = problem.exo.F
        batch, D, q = problem.batch, G.shape[-1], F.shape[-1]
        ratio = torch.full((batch,), math.inf, dtype=torch.float64, device=G.device)
        settles = torch.isfinite(rho) & (rho < 1)
        if not bool(settles.any()):
            return ratio.cpu()
        if q == 0:                          # no reference: e = Ee X dies with the transient
            return torch.where(settles.to(ratio.device), torch.zeros_like(ratio), ratio).cpu()
        # each episode's own window, so that its ratio is the same in any batch
        safe = torch.where(settles, rho, torch.full_like(rho, 0.5)).clamp(1e-300, 1 - 1e-16).double().cpu()
        start = torch.ceil(math.log(TRANSIENT) / torch.log(safe)).clamp(1, MAX_STEPS).long()
        counts = _episode_average_steps(F.expand(batch, -1, -1))
        Fb, Cr = F.expand(batch, -1, -1), Er[..., D - q:]
        E, closed = _steady_error_map(G, Ee, q)
        wa = _power_times(Fb, X0[:, D - q:].unsqueeze(-1), start)[..., 0]           # (batch, q)
        e2, r2 = _reference_sums(Fb, (E, Cr), wa, counts)
        sampled = torch.nonzero(settles.to(closed.device) & ~closed).flatten()
        if len(sampled):                    # no steady-state map: the samples of the whole loop
            e2[sampled] = _sampled_error_sums(G[sampled], Ee[sampled], X0[sampled], start[sampled],
                                              counts[sampled])
        value = (e2 / r2.clamp_min(torch.finfo(G.dtype).tiny)).sqrt()
        return torch.where(settles, value, ratio).cpu().double()


def _sampled_error_sums(G, Ee, X0, start, counts) -> torch.Tensor:
    """``sum |e|^2 (batch,)`` over each episode's window from the samples of the whole loop
    ``G (batch, D, D)`` from ``X0 (batch, D)``: transient included, no steady-state map needed."""
    G, Ee, _, X0 = _aligned(G, Ee, Ee, X0)
    Xa = _power_times(G, X0.unsqueeze(-1), start)                                    # (batch, D, 1)
    return _tail_sums(G, Ee, Xa, counts)


# The plotted trajectory: the transient and a few periods of the reference, within these bounds.
PLOT_MIN, PLOT_MAX = 200, 1500


def plot_steps(problem: TrackingProblem, K: torch.Tensor) -> int:
    """A length that shows episode 0's transient (to 1e-3 of its start) and three periods of the
    reference's slowest oscillation, between PLOT_MIN and PLOT_MAX samples."""
    with torch.no_grad():
        if problem.servo is not None:
            rho = spectral_radius(servo_loop(problem, K[:1].expand_as(K))[4][:1])
            F = problem.servo.exo.F[:1]
        else:
            rho, F = closed_loop_radius(problem, K)[:1], problem.exo.F[:1]
    rho = float(rho[0])
    transient = math.ceil(math.log(1e-3) / math.log(rho)) if 0 < rho < 1 else PLOT_MAX
    period = _average_steps(F) / 100 if F.shape[-1] else 1
    return int(min(PLOT_MAX, max(PLOT_MIN, transient + 3 * period)))


def tracking_trajectory(problem: TrackingProblem, K: torch.Tensor, steps: int, first: int | None = None):
    """``y (batch, steps, p)`` and ``r (batch, steps, p)`` of ``K``'s noise-free loop: the lqt
    problem's own from the warm start, a servo problem's around the true plant (plant at x0,
    controller at rest). Needs a model (a plant seen only through reset/step: lqt only).
    ``first``: only the first episodes (batch ``first``), by their loops' matrices where the
    problem has them (a figure of episode 0 need not step a 4,096-episode sweep)."""
    from .evaluation import rollout
    with torch.no_grad():
        if problem.servo is None and not fusable(problem):
            out = rollout(problem, K, steps)
            return (out.y, out.r) if first is None else (out.y[:first], out.r[:first])
        G, Ee, Er, X, _ = servo_loop(problem, K) if problem.servo is not None else _lqt_loop(problem, K)
        if first is not None:
            G, Ee, Er, X = G[:first], Ee[:first], Er[:first], X[:first]
        Ey = Ee + Er                                                      # y = e + r
        ys, rs, X = [], [], X.unsqueeze(-1)
        for _ in range(steps):
            ys.append((Ey @ X)[..., 0]), rs.append((Er @ X)[..., 0])
            X = G @ X
        return torch.stack(ys, 1), torch.stack(rs, 1)
