"""Closed-loop evaluation of a gain: noise-free tracking and the discounted cost.

Both are plain torch code through :class:`TrackingProblem`, hence differentiable in K.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from .draws import STREAMS, keyed_normal
from .eigen import spectral_radius
from .fused import closed_loop, flatten_state, fusable, subproblem
from .problem import LoopState, TrackingProblem, applied_input
from .reconstruction import Window

__all__ = ["Rollout", "rollout", "tracking_rms", "evaluation_rms", "closed_form_rms", "gramian",
           "discounted_cost", "warm_start",
           "closed_loop_matrix", "closed_loop_radius", "excited_windows", "cost_horizon", "cost_ratio"]


class Rollout(NamedTuple):
    """``y (batch, T, p)``, ``r (batch, T, p)``, ``e = y - r``, ``u (batch, T, m)`` (the input
    applied: a saturating plant's, not the command), ``U (batch, T)``."""

    y: torch.Tensor
    r: torch.Tensor
    e: torch.Tensor
    u: torch.Tensor
    U: torch.Tensor


def warm_start(problem: TrackingProblem, state: LoopState | None = None) -> LoopState:
    """N steps of zero input from x0, so that the window holds a true history."""
    state = problem.initial_state() if state is None else state
    zero = torch.zeros(problem.batch, problem.plant.ninputs, dtype=state.x.dtype, device=state.x.device)
    for _ in range(problem.window):
        state, _, _ = problem.step(state, zero)
    return state


def rollout(problem: TrackingProblem, K: torch.Tensor, steps: int,
            state: LoopState | None = None) -> Rollout:
    """``steps`` steps of ``u = -K zp`` (``K (batch, m, nzp)``), no probing.

    Plain torch code through :class:`TrackingProblem`, hence differentiable in ``K``.

    Parameters
    ----------
    problem : TrackingProblem
        The closed loop's plant, reference and cost, ``batch`` episodes.
    K : torch.Tensor
        ``(batch, m, nzp)``: the gains.
    steps : int
        T, the number of steps.
    state : LoopState, optional
        The state to start from (default: N steps of zero input from x0, so that the window
        holds a true history).

    Returns
    -------
    Rollout
        ``y (batch, T, p)``, ``r (batch, T, p)``, ``e = y - r (batch, T, p)``, ``u (batch, T, m)``
        (the input applied: a saturating plant's, not the command) and ``U (batch, T)``.
    """
    state = warm_start(problem) if state is None else state
    ys, rs, es, us, Us = [], [], [], [], []
    for _ in range(steps):
        u = problem.policy(K, state)
        y, r = problem.plant.output(state.x), problem.exo.reference(state.w)
        state, U, e = problem.step(state, u)
        ys.append(y), rs.append(r), es.append(e), us.append(applied_input(state)), Us.append(U)
    return Rollout(*(torch.stack(v, 1) for v in (ys, rs, es, us, Us)))


def tracking_rms(e: torch.Tensor, tail: float = 0.5) -> torch.Tensor:
    """RMS of ``e (batch, T, p)`` over the last ``tail`` fraction of the samples -> ``(batch,)``.

    Parameters
    ----------
    e : torch.Tensor
        ``(batch, T, p)``: the tracking error, for example :func:`rollout`'s ``e``.
    tail : float
        The fraction of the T samples, at the end, to average over (at least the last sample).

    Returns
    -------
    torch.Tensor
        ``(batch,)``: ``sqrt(mean_k |e[k]|^2)`` over the tail.
    """
    return e[:, _tail_start(e.shape[1], tail):].pow(2).sum(-1).mean(-1).sqrt()


def _tail_start(steps: int, tail: float) -> int:
    """The first sample :func:`tracking_rms` averages over, of ``steps``."""
    return min(steps - 1, int(round(steps * (1.0 - tail))))


def gramian(G: torch.Tensor, W: torch.Tensor, count: int | torch.Tensor) -> torch.Tensor:
    """``sum_{j<count} (G^j)' W G^j`` for ``G, W (batch, D, D)`` by doubling: ``O(log count)``
    batched products (``X_2a = X_a + (G^a)' X_a G^a``; the binary digits of ``count`` pick the
    blocks, each shifted by the powers already summed). ``count``: one for every episode, or
    ``(batch,)`` each episode's own (its digits then pick per episode)."""
    total = torch.zeros_like(W)
    shift = torch.eye(G.shape[-1], dtype=G.dtype, device=G.device).expand_as(G)     # G^(summed)
    P, X = G, W                                                      # G^(2^b), its block's sum
    if isinstance(count, torch.Tensor):
        left = count.to(G.device).clone()
    else:                               # one count for all: every episode takes every digit alike
        left = torch.full((W.shape[0],), int(count), dtype=torch.long, device=G.device)
    while bool((left > 0).any()):
        bit = (left & 1).bool().reshape(-1, 1, 1)
        total = torch.where(bit, total + shift.transpose(-1, -2) @ X @ shift, total)
        shift = torch.where(bit, shift @ P, shift)
        left = left >> 1
        if bool((left > 0).any()):
            X = X + P.transpose(-1, -2) @ X @ P
            P = P @ P
    return total


def closed_form_rms(problem: TrackingProblem, K: torch.Tensor, steps: int, tail: float = 0.5,
                    state: LoopState | None = None) -> torch.Tensor:
    """:func:`tracking_rms` of :func:`rollout` ``(batch,)`` without stepping: with the closed
    loop ``s[k+1] = Gcl s[k]``, ``e[k] = Ce s[k]`` (:mod:`.fused`, a :class:`LinearPlant`),
    the tail's sum of squares is ``s[a]' (sum_j (Gcl^j)' Ce'Ce Gcl^j) s[a]`` from one matrix
    power and one :func:`gramian`. Agrees with the rollout to rounding (tests/system/
    test_evaluation.py); where the loop grows past the range of the dtype it gives Inf or NaN
    (:func:`evaluation_rms` falls back to the rollout there)."""
    state = warm_start(problem) if state is None else state
    Gcl, parts = closed_loop(problem, K)
    start = _tail_start(steps, tail)
    s = torch.linalg.matrix_power(Gcl, start) @ flatten_state(state).unsqueeze(-1)     # (batch, D, 1)
    X = gramian(Gcl, parts.Ce.transpose(-1, -2) @ parts.Ce, steps - start)
    sumsq = (s.transpose(-1, -2) @ X @ s)[:, 0, 0]
    return (sumsq.clamp_min(0.0) / (steps - start)).sqrt()


def evaluation_rms(problem: TrackingProblem, K: torch.Tensor, steps: int, tail: float = 0.5) -> torch.Tensor:
    """The tracking RMS of the noise-free evaluation rollout of ``K (batch, m, nzp)`` from the
    warm start ``(batch,)``: in closed form where the plant is linear (:func:`.fused.fusable`),
    step by step for the episodes where that is not finite (a loop that overflows) and for
    every other plant."""
    with torch.no_grad():
        if not fusable(problem):
            return tracking_rms(rollout(problem, K, steps).e, tail)
        rms = closed_form_rms(problem, K, steps, tail)
        bad = torch.nonzero(~torch.isfinite(rms)).flatten()
        if len(bad):
            rms[bad] = tracking_rms(rollout(subproblem(problem, bad), K[bad], steps).e, tail)
        return rms


def discounted_cost(problem: TrackingProblem, K: torch.Tensor, horizon: int,
                    state: LoopState | None = None) -> torch.Tensor:
    """``sum_{k<horizon} gamma^k U[k]`` under ``u = -K zp`` from ``state`` -> ``(batch,)``.

    Differentiable in ``K``. With a ``state`` of several windows per episode ``(batch, S, ...)``
    their costs are summed.

    Parameters
    ----------
    problem : TrackingProblem
        The closed loop's plant, reference, weights and discount gamma ``(batch,)``.
    K : torch.Tensor
        ``(batch, m, nzp)``: the gains.
    horizon : int
        The number of steps summed.
    state : LoopState, optional
        The state to start from (default: N steps of zero input from x0).

    Returns
    -------
    torch.Tensor
        ``(batch,)``: the discounted cost.
    """
    state = warm_start(problem) if state is None else state
    total = torch.zeros(problem.batch, dtype=state.x.dtype, device=state.x.device)
    discount = torch.ones_like(total)
    for _ in range(horizon):
        state, U, _ = problem.step(state, problem.policy(K, state))
        total = total + discount * U.reshape(problem.batch, -1).sum(-1)
        discount = discount * problem.gamma
    return total


def closed_loop_matrix(problem: TrackingProblem, K: torch.Tensor) -> torch.Tensor:
    """The linear map of one closed-loop step ``u = -K zp`` on the simulator's state.

    The state is ``s = [x; ubar; ybar; wbar]`` (``d = n + N(m + p + q)``) with the reference
    set to zero: the reference is an input of the loop, not part of what has to be stable. The
    map is read off :meth:`TrackingProblem.step` itself, one basis vector per column, so it is
    exact for any ``K (batch, m, nzp)``, not just for gains of the form ``K_X M``. Uses the
    model: ground-truth side only. Returns ``(batch, d, d)``.
    """
    batch = problem.batch
    n, m, p = problem.plant.nstates, problem.plant.ninputs, problem.plant.noutputs
    q, N = problem.exo.nstates, problem.window
    sizes = (n, N * m, N * p, N * q)
    d = sum(sizes)
    like = dict(dtype=problem.x0.dtype, device=problem.x0.device)
    E = torch.eye(d, **like).expand(batch, d, d)                        # (batch, S = d, d)
    x, ub, yb, wb = torch.split(E, sizes, dim=-1)
    state = LoopState(x, torch.zeros(batch, d, q, **like),
                      Window(ub.reshape(batch, d, N, m), yb.reshape(batch, d, N, p), wb.reshape(batch, d, N, q)))
    nxt, _, _ = problem.step(state, problem.policy(K, state))
    w = nxt.window
    image = torch.cat([nxt.x, w.ubar.flatten(-2), w.ybar.flatten(-2), w.wbar.flatten(-2)], -1)
    return image.transpose(-1, -2)                                  # column i: image of e_i


def closed_loop_radius(problem: TrackingProblem, K: torch.Tensor) -> torch.Tensor:
    """Spectral radius of :func:`closed_loop_matrix` ``(batch,)``; below 1: ``K`` stabilizes."""
    return spectral_radius(closed_loop_matrix(problem, K))


# -- closed-loop cost of a gain from excited, consistent initial windows (policy cost) --



def excited_windows(problem: TrackingProblem, count: int, *, seed: int, state_scale: float = 1.0,
                    input_scale: float = 1.0) -> LoopState:
    """``count`` consistent windows per episode: a state with ``x (batch, count, n)``,
    ``w (batch, count, q)`` and a window of N samples each.

    ``x``, ``w`` and the N inputs are Gaussian with standard deviations ``state_scale |w0|``,
    ``|w0|`` and ``input_scale |w0|`` (``|w0|``: the reference amplitude, per episode). Drawn
    keyed per episode (:mod:`.draws`: seed, the episode's global index), so identical on every
    device and in every batch or shard that holds the episode.
    """
    batch, S, N = problem.batch, count, problem.window
    n, m, q = problem.plant.nstates, problem.plant.ninputs, problem.exo.nstates
    dtype, device = problem.x0.dtype, problem.x0.device
    episodes = torch.arange(batch) if problem.episodes is None else problem.episodes
    draw = lambda part, shape: keyed_normal(seed, STREAMS["windows"], episodes, part, shape).to(device, dtype)  # noqa: E731
    amp = problem.reference_amplitude().clamp_min(torch.finfo(dtype).tiny).reshape(batch, 1, 1)
    x, w = state_scale * amp * draw(0, (S, n)), amp * draw(1, (S, q))
    u = input_scale * amp.unsqueeze(-1) * draw(2, (S, N, m))
    state = LoopState(x, w, problem.recon.empty(batch, S, dtype=dtype, device=device))
    for i in range(N):
        state, _, _ = problem.step(state, u[:, :, i])
    return state


def cost_horizon(gamma: torch.Tensor, rel: float = 1e-12, cap: int = 2000) -> int:
    """Steps T with ``gamma^T <= rel`` for the largest gamma, at most ``cap``."""
    g = float(gamma.max())
    if g <= 0.0:
        return 1
    if g >= 1.0:
        return cap
    return int(min(cap, max(1, math.ceil(math.log(rel) / math.log(g)))))


def cost_ratio(problem: TrackingProblem, K: torch.Tensor, K_star: torch.Tensor, state: LoopState,
               horizon: int) -> torch.Tensor:
    """``J(K) / J(K*)`` from the windows ``state`` (each episode's windows summed) -> ``(batch,)``.

    ``K``, ``K_star (batch, m, nzp)``. At least 1 up to truncation; inf or NaN where K diverges.
    """
    with torch.no_grad():
        return discounted_cost(problem, K, horizon, state) / discounted_cost(problem, K_star, horizon, state)
