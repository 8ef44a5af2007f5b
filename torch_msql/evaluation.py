"""Closed-loop evaluation of a gain: noise-free tracking and the discounted cost.

Both are plain torch code through :class:`TrackingProblem`, hence differentiable in K.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .problem import LoopState, TrackingProblem

__all__ = ["Rollout", "rollout", "tracking_rms", "discounted_cost", "warm_start"]


class Rollout(NamedTuple):
    """``y (batch, T, p)``, ``r (batch, T, p)``, ``e = y - r``, ``u (batch, T, m)``, ``U (batch, T)``."""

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
    """``steps`` steps of ``u = -K zp`` (``K (batch, m, nzp)``), no probing."""
    state = warm_start(problem) if state is None else state
    ys, rs, es, us, Us = [], [], [], [], []
    for _ in range(steps):
        u = problem.policy(K, state)
        y, r = problem.plant.output(state.x), problem.exo.reference(state.w)
        state, U, e = problem.step(state, u)
        ys.append(y), rs.append(r), es.append(e), us.append(u), Us.append(U)
    return Rollout(*(torch.stack(v, 1) for v in (ys, rs, es, us, Us)))


def tracking_rms(e: torch.Tensor, tail: float = 0.5) -> torch.Tensor:
    """RMS of ``e (batch, T, p)`` over the last ``tail`` fraction of the samples -> ``(batch,)``."""
    T = e.shape[1]
    start = min(T - 1, int(round(T * (1.0 - tail))))
    return e[:, start:].pow(2).sum(-1).mean(-1).sqrt()


def discounted_cost(problem: TrackingProblem, K: torch.Tensor, horizon: int,
                    state: LoopState | None = None) -> torch.Tensor:
    """``sum_{k<horizon} gamma^k U[k]`` under ``u = -K zp`` from ``state`` -> ``(batch,)``."""
    state = warm_start(problem) if state is None else state
    total = torch.zeros(problem.batch, dtype=state.x.dtype, device=state.x.device)
    discount = torch.ones_like(total)
    for _ in range(horizon):
        state, U, _ = problem.step(state, problem.policy(K, state))
        total = total + discount * U.reshape(problem.batch, -1).sum(-1)
        discount = discount * problem.gamma
    return total
