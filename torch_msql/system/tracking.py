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
hundred periods of the reference's slowest oscillation (at least ``MIN_AVERAGE`` steps): the start by one matrix power,
the average from the samples, BLOCK at a time.
A loop that does not settle (rho >= 1) has ratio Inf. Uses the model: measurement only.
"""

from __future__ import annotations

import math

import torch

from .evaluation import closed_loop_radius, warm_start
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
# Samples of the average computed per product.
BLOCK = 64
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
        angles = torch.linalg.eigvals(F).angle().abs().double().cpu()                # (batch, q)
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


def _tail_sums(G: torch.Tensor, maps, X: torch.Tensor, counts: torch.Tensor) -> list[torch.Tensor]:
    """``sum_{k<count} |M G^k X|^2`` ``(batch,)`` for each ``M (batch, p, D)`` of ``maps`` and each
    episode's ``counts (batch,)``, from the samples themselves, BLOCK steps per product (``[M; M G;
    ...] X``). Not as a quadratic form of a Gramian: a servo loop's e is the small difference of
    large terms, and the Gramian's rounding (eps times its size) would swamp it."""
    stacked, P = [], torch.eye(G.shape[-1], dtype=G.dtype, device=G.device).expand_as(G)
    for _ in range(BLOCK):
        stacked.append(P)
        P = G @ P
    powers = torch.cat(stacked, -2)                                     # (batch, BLOCK D, D)
    D = G.shape[-1]
    blocks = [torch.cat([M @ powers[:, i * D:(i + 1) * D] for i in range(BLOCK)], -2) for M in maps]
    sums = [torch.zeros(G.shape[0], dtype=G.dtype, device=G.device) for _ in maps]
    counts = counts.to(G.device)
    done, count = 0, int(counts.max())
    while done < count:
        take = (counts - done).clamp(0, BLOCK)                           # (batch,) samples left here
        for total, block in zip(sums, blocks):
            p = block.shape[-2] // BLOCK
            rows = torch.arange(BLOCK * p, device=G.device) < (take * p).unsqueeze(-1)      # (batch, rows)
            total += torch.where(rows.unsqueeze(-1), block @ X, 0.0).pow(2).sum((-1, -2))
        X, done = P @ X, done + BLOCK
    return sums


def tracking_ratio(problem: TrackingProblem, K: torch.Tensor) -> torch.Tensor:
    """Steady-state RMS(e)/RMS(r) ``(batch,)`` of ``K (batch, m, nzp)`` (module docstring): the lqt
    problem's own loop, or for a servo problem the true plant under the exported controller. NaN
    where the plant has no model (a plant seen only through reset/step)."""
    with torch.no_grad():
        if problem.servo is None and not fusable(problem):
            return torch.full((problem.batch,), math.nan, dtype=torch.float64)
        if problem.servo is not None:
            G, Ee, Er, X0, inner = servo_loop(problem, K)
            rho = torch.linalg.eigvals(inner).abs().amax(-1)
            F = problem.servo.exo.F
        else:
            G, Ee, Er, X0, _ = _lqt_loop(problem, K)
            rho = closed_loop_radius(problem, K)
            F = problem.exo.F
        ratio = torch.full((problem.batch,), math.inf, dtype=torch.float64, device=G.device)
        settles = torch.isfinite(rho) & (rho < 1)
        if not bool(settles.any()):
            return ratio.cpu()
        G, Ee, Er, X0 = _aligned(G, Ee, Er, X0)
        # each episode's own transient and average, so that its ratio is the same in any batch
        safe = torch.where(settles, rho, torch.full_like(rho, 0.5)).clamp(1e-300, 1 - 1e-16).double().cpu()
        start = torch.ceil(math.log(TRANSIENT) / torch.log(safe)).clamp(1, MAX_STEPS).long()
        counts = _episode_average_steps(F.expand(problem.batch, -1, -1))
        Xa = _power_times(G, X0.unsqueeze(-1), start)                                 # (batch, D, 1)
        sums = _tail_sums(G, (Ee, Er), Xa, counts)
        value = (sums[0] / sums[1].clamp_min(torch.finfo(G.dtype).tiny)).sqrt()
        return torch.where(settles, value, ratio).cpu().double()


# The plotted trajectory: the transient and a few periods of the reference, within these bounds.
PLOT_MIN, PLOT_MAX = 200, 1500


def plot_steps(problem: TrackingProblem, K: torch.Tensor) -> int:
    """A length that shows episode 0's transient (to 1e-3 of its start) and three periods of the
    reference's slowest oscillation, between PLOT_MIN and PLOT_MAX samples."""
    with torch.no_grad():
        if problem.servo is not None:
            rho = torch.linalg.eigvals(servo_loop(problem, K[:1].expand_as(K))[4][:1]).abs().amax(-1)
            F = problem.servo.exo.F[:1]
        else:
            rho, F = closed_loop_radius(problem, K)[:1], problem.exo.F[:1]
    rho = float(rho[0])
    transient = math.ceil(math.log(1e-3) / math.log(rho)) if 0 < rho < 1 else PLOT_MAX
    period = _average_steps(F) / 100 if F.shape[-1] else 1
    return int(min(PLOT_MAX, max(PLOT_MIN, transient + 3 * period)))


def tracking_trajectory(problem: TrackingProblem, K: torch.Tensor, steps: int):
    """``y (batch, steps, p)`` and ``r (batch, steps, p)`` of ``K``'s noise-free loop: the lqt
    problem's own from the warm start, a servo problem's around the true plant (plant at x0,
    controller at rest). Needs a model (a plant seen only through reset/step: lqt only)."""
    from .evaluation import rollout
    with torch.no_grad():
        if problem.servo is None:
            out = rollout(problem, K, steps)
            return out.y, out.r
        G, Ee, Er, X, _ = servo_loop(problem, K)
        n = problem.servo.plant.nstates
        Ey = torch.zeros_like(Ee)
        Ey[..., :n] = Ee[..., :n]                                         # y = C x
        ys, rs, X = [], [], X.unsqueeze(-1)
        for _ in range(steps):
            ys.append((Ey @ X)[..., 0]), rs.append((Er @ X)[..., 0])
            X = G @ X
        return torch.stack(ys, 1), torch.stack(rs, 1)
