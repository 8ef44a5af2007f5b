"""Closed-loop cost of a gain from a set of excited, consistent initial windows.

The baselines of issue 5 (BPTT, the critic network) and their comparison measure a gain by
``J(K) = sum_{k<T} gamma^k U[k]`` under ``u = -K zp``, averaged over initial windows. A window is
consistent when it is a true history of the plant: a random plant state ``x``, a random
reference state ``w`` and N random inputs, simulated forward N steps from an empty window. Such
windows span all of R^nzp (ubar is free), so K* is the unique minimizer of J over them, up to
the horizon's truncation (``gamma^T``).
"""

from __future__ import annotations

import math

import torch

from .evaluation import discounted_cost
from .problem import LoopState, TrackingProblem

__all__ = ["excited_windows", "cost_horizon", "cost_ratio"]


def excited_windows(problem: TrackingProblem, count: int, *, seed: int, state_scale: float = 1.0,
                    input_scale: float = 1.0) -> LoopState:
    """``count`` consistent windows per episode: a state with ``x (batch, count, n)``,
    ``w (batch, count, q)`` and a window of N samples each.

    ``x``, ``w`` and the N inputs are Gaussian with standard deviations ``state_scale |w0|``,
    ``|w0|`` and ``input_scale |w0|`` (``|w0|``: the reference amplitude, per episode). Drawn
    from a CPU generator seeded with ``seed``, so identical on every device.
    """
    B, S, N = problem.batch, count, problem.window
    n, m, q = problem.plant.nstates, problem.plant.ninputs, problem.exo.nstates
    dtype, device = problem.x0.dtype, problem.x0.device
    gen = torch.Generator().manual_seed(seed)
    draw = lambda *shape: torch.randn(*shape, generator=gen, dtype=dtype).to(device)  # noqa: E731
    amp = problem.exo.w0.norm(dim=-1).clamp_min(torch.finfo(dtype).tiny).reshape(B, 1, 1)
    x, w = state_scale * amp * draw(B, S, n), amp * draw(B, S, q)
    u = input_scale * amp.unsqueeze(-1) * draw(B, S, N, m)
    state = LoopState(x, w, problem.recon.empty(B, S, dtype=dtype, device=device))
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
