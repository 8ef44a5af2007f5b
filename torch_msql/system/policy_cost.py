"""The exact discounted cost of a gain, in closed form: what a user pays for a learned K.

The noise-free closed loop ``u = -K zp`` is linear on the simulator's state

    S = [x (n); w (q); ubar (N m); ybar (N p); wbar (N q)]          (D = n + q + N (m + p + q))

``S[k+1] = A_K S[k]`` with the utility ``U[k] = S[k]' W_K S[k]``. So the discounted cost from
``S[0]`` is ``S[0]' P_K S[0]`` with ``P_K = W_K + gamma A_K' P_K A_K`` (a discounted Stein /
Lyapunov equation), finite exactly when ``sqrt(gamma) rho(A_K) < 1``; it is solved by doubling
(``2^j`` terms of the series after j squarings), batched over episodes. Both maps are read off
:meth:`TrackingProblem.plant_step` itself, one basis vector per column, so they hold for any
``K (batch, m, nzp)``.

The initial-state distribution (:func:`initial_moment`) is that of
:func:`.evaluation.excited_windows`: ``x ~ N(0, (state_scale a)^2 I)``, ``w ~ N(0, a^2 I)``
(``a = |w0|``, the reference amplitude of the episode) and N inputs ``~ N(0, (input_scale a)^2
I)`` that fill the window through the plant, so every window is consistent (``X = M zp``
holds). ``J(K) = E[S0' P_K S0] = tr(P_K Sigma0)``.

The excess cost ``J(K) / J(K*) - 1`` is computed from the advantage, not as a difference of two
costs (which would lose all digits near K*): along the K-trajectory the optimal Q-function
gives ``J(K; S0) - J(K*; S0) = sum_k gamma^k d_k' H*_uu d_k`` with ``d_k = (K - K*) zp[k]``
(consistent windows), the same Stein equation with ``W = C_d H*_uu C_d'``. It is 0 at K* and
grows quadratically off it. Where ``sqrt(gamma) rho(A_K) >= 1`` it is ``inf`` (``null`` in JSON,
:func:`~torch_msql.formatting.json_floats`).

Without a model (:func:`improvement_gap`): from an evaluated Q-kernel ``H_K`` of the policy K
(policy evaluation on data, as policy iteration and the hybrid solve it) and the second moment
of the data's windows, ``J(K) / E[min_u Q_K(zp, u)] - 1``, a lower bound of the excess (policy
improvement: ``J* <= min_u Q_K <= J(K)``), tight to second order near K*.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from .eigen import spectral_radius
from .evaluation import closed_loop_radius
from .problem import LoopState, TrackingProblem
from .reconstruction import Window

__all__ = ["LoopMaps", "loop_maps", "initial_map", "initial_moment", "flat_state", "stein", "policy_cost",
           "excess_cost", "CostReport", "cost_report", "improvement_gap", "MAX_DOUBLINGS"]

# Squarings of the doubling: 2^60 terms, far past any loop with sqrt(gamma) rho < 1 - 1e-15.
MAX_DOUBLINGS = 60


def _sizes(problem: TrackingProblem) -> tuple[int, ...]:
    n, m, p = problem.plant.nstates, problem.plant.ninputs, problem.plant.noutputs
    q, N = problem.exo.nstates, problem.window
    return n, q, N * m, N * p, N * q


def _basis_state(problem: TrackingProblem, E: torch.Tensor) -> LoopState:
    """The states whose flattened vectors are the rows of ``E (batch, S, D)``."""
    batch, S = E.shape[:2]
    m, p, q, N = problem.plant.ninputs, problem.plant.noutputs, problem.exo.nstates, problem.window
    x, w, ub, yb, wb = torch.split(E, _sizes(problem), dim=-1)
    return LoopState(x, w, Window(ub.reshape(batch, S, N, m), yb.reshape(batch, S, N, p),
                                  wb.reshape(batch, S, N, q)))


def flat_state(state: LoopState) -> torch.Tensor:
    """``S (batch, *S, D)`` of a state, in the order of the module doc."""
    w = state.window
    return torch.cat([state.x, state.w, w.ubar.flatten(-2), w.ybar.flatten(-2), w.wbar.flatten(-2)], -1)


class LoopMaps(NamedTuple):
    """``A (batch, D, D)``: ``S[k+1] = A S[k]``; ``Ce (batch, D, p)``, ``Cu (batch, D, m)``: the
    tracking error and the input of a step are ``Ce' S``, ``Cu' S``."""

    A: torch.Tensor
    Ce: torch.Tensor
    Cu: torch.Tensor


def loop_maps(problem: TrackingProblem, K: torch.Tensor) -> LoopMaps:
    """The closed loop ``u = -K zp`` (``K (batch, m, nzp)``) as linear maps on S, noise-free and
    without step hooks (the model's own plant). Uses the model: ground-truth side only."""
    batch, D = problem.batch, sum(_sizes(problem))
    E = torch.eye(D, dtype=problem.x0.dtype, device=problem.x0.device).expand(batch, D, D)
    state = _basis_state(problem, E)
    u = problem.policy(K, state)                                    # (batch, D, m)
    nxt, _, e = problem.plant_step(state, u)
    return LoopMaps(flat_state(nxt).transpose(-1, -2), e, u)


def initial_map(problem: TrackingProblem, state_scale: float = 1.0, input_scale: float = 1.0) -> torch.Tensor:
    """``L (batch, D, V)``: the windows of :func:`.evaluation.excited_windows` are ``S0 = L v`` with
    ``v = [x; w; u_0; ...; u_(N-1)] ~ N(0, I)`` (``V = n + q + N m``; its draws in that order),
    the scales folded in; read off N plant steps from an empty window."""
    batch, N = problem.batch, problem.window
    n, m, q = problem.plant.nstates, problem.plant.ninputs, problem.exo.nstates
    like = dict(dtype=problem.x0.dtype, device=problem.x0.device)
    V = n + q + N * m
    E = torch.eye(V, **like).expand(batch, V, V)
    state = LoopState(E[..., :n], E[..., n:n + q], problem.recon.empty(batch, V, **like))
    for i in range(N):
        state, _, _ = problem.plant_step(state, E[..., n + q + i * m:n + q + (i + 1) * m])
    L = flat_state(state).transpose(-1, -2)                         # (batch, D, V)
    amp = problem.reference_amplitude().clamp_min(torch.finfo(L.dtype).tiny)
    scale = torch.cat([torch.full((n,), state_scale, **like), torch.ones(q, **like),
                       torch.full((N * m,), input_scale, **like)])
    return L * (amp.reshape(-1, 1, 1) * scale)


def initial_moment(problem: TrackingProblem, state_scale: float = 1.0, input_scale: float = 1.0) -> torch.Tensor:
    """``Sigma0 = E[S0 S0'] = L L' (batch, D, D)`` of the windows of
    :func:`.evaluation.excited_windows` (same distribution, same scales; :func:`initial_map`)."""
    L = initial_map(problem, state_scale, input_scale)
    return L @ L.transpose(-1, -2)


def stein(A: torch.Tensor, W: torch.Tensor, gamma: torch.Tensor,
          rho: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``P = sum_k gamma^k (A^k)' W A^k`` for ``A, W (batch, D, D)``, ``gamma (batch,)``, by
    doubling; also ``finite (batch,)``: ``sqrt(gamma) rho(A) < 1`` (elsewhere P is NaN: the
    series diverges). ``rho (batch,)``: the spectral radius of A where already known."""
    G = gamma.to(A.dtype).sqrt().reshape(-1, 1, 1) * A
    if rho is None:
        rho = spectral_radius(A)
    finite = gamma.to(A.dtype).sqrt() * rho.to(A.dtype) < 1.0
    G = torch.where(finite.reshape(-1, 1, 1), G, torch.zeros_like(G))   # keep the loop finite
    P = W.clone()
    eps = torch.finfo(A.dtype).eps
    for _ in range(MAX_DOUBLINGS):
        step = G.transpose(-1, -2) @ P @ G
        P = P + step
        if bool((step.abs().flatten(1).amax(-1) <= eps * P.abs().flatten(1).amax(-1)).all()):
            break
        G = G @ G
    P = 0.5 * (P + P.transpose(-1, -2))
    return torch.where(finite.reshape(-1, 1, 1), P, torch.full_like(P, math.nan)), finite


def _cost(maps: LoopMaps, Wd: torch.Tensor, Sigma0: torch.Tensor, gamma: torch.Tensor,
          rho: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    P, finite = stein(maps.A, Wd, gamma, rho)
    J = (P * Sigma0).sum((-2, -1))
    return torch.where(finite, J, torch.full_like(J, math.inf)), finite


def _loop_rho(problem: TrackingProblem, radius: torch.Tensor) -> torch.Tensor:
    """The spectral radius of the loop on S ``(batch,)`` from :func:`.evaluation.closed_loop_radius`:
    S's w block is driven by nothing else (w[k+1] = F w[k]), so the spectrum of the loop on S is
    that of the loop without the reference and that of F (one eigvals of size D less)."""
    if problem.exo.nstates == 0:              # no reference state (the servo error system)
        return radius
    return torch.maximum(radius, spectral_radius(problem.exo.F).to(radius))


def policy_cost(problem: TrackingProblem, K: torch.Tensor, Sigma0: torch.Tensor | None = None,
                radius: torch.Tensor | None = None) -> torch.Tensor:
    """``J(K) = E[sum_k gamma^k U[k]] (batch,)`` from :func:`initial_moment` (or ``Sigma0``);
    ``inf`` where ``sqrt(gamma) rho >= 1``. ``radius (batch,)``: :func:`.evaluation.closed_loop_radius`
    of K, where already known (rho then follows without an eigvals of the loop on S)."""
    Sigma0 = initial_moment(problem) if Sigma0 is None else Sigma0
    maps = loop_maps(problem, K)
    W = maps.Ce @ problem.Q @ maps.Ce.transpose(-1, -2) + maps.Cu @ problem.R @ maps.Cu.transpose(-1, -2)
    rho = None if radius is None else _loop_rho(problem, radius)
    return _cost(maps, W, Sigma0, problem.gamma, rho)[0]


class CostReport(NamedTuple):
    """Per episode ``(batch,)``: ``excess`` = J(K)/J(K*) - 1 (inf: J(K) infinite), ``cost`` =
    J(K), ``cost_star`` = J(K*), ``radius``: spectral radius of the closed loop without the
    reference (:func:`.evaluation.closed_loop_radius`), ``stable``: ``radius < 1``,
    ``finite``: ``sqrt(gamma) rho < 1`` (J(K) finite)."""

    excess: torch.Tensor
    cost: torch.Tensor
    cost_star: torch.Tensor
    radius: torch.Tensor
    stable: torch.Tensor
    finite: torch.Tensor


def excess_cost(problem: TrackingProblem, K: torch.Tensor, K_star: torch.Tensor, Huu_star: torch.Tensor,
                Sigma0: torch.Tensor | None = None) -> torch.Tensor:
    """``J(K) / J(K*) - 1 (batch,)`` by the advantage (see the module doc): ``K``, ``K_star
    (batch, m, nzp)``, ``Huu_star (batch, m, m)`` (the u-block of H*). inf where J(K) is."""
    return cost_report(problem, K, K_star, Huu_star, Sigma0).excess


def cost_report(problem: TrackingProblem, K: torch.Tensor, K_star: torch.Tensor, Huu_star: torch.Tensor,
                Sigma0: torch.Tensor | None = None, J_star: torch.Tensor | None = None,
                star: LoopMaps | None = None) -> CostReport:
    """The excess cost, both costs and the stability of ``K`` in one pass (see :class:`CostReport`).
    A non-finite K counts as unstable with infinite cost. ``J_star (batch,)``: J(K*) from
    :func:`policy_cost` with the same ``Sigma0``, when already known (one Lyapunov solve less);
    ``star``: :func:`loop_maps` of ``K_star``, when already known."""
    with torch.no_grad():
        Sigma0 = initial_moment(problem) if Sigma0 is None else Sigma0
        good = torch.isfinite(K).flatten(1).all(-1)
        K = torch.where(good.reshape(-1, 1, 1), K, K_star)          # a stand-in, overwritten below
        star = loop_maps(problem, K_star) if star is None else star
        if J_star is None:
            W = star.Ce @ problem.Q @ star.Ce.transpose(-1, -2) + star.Cu @ problem.R @ star.Cu.transpose(-1, -2)
            J_star, _ = _cost(star, W, Sigma0, problem.gamma)
        maps = loop_maps(problem, K)
        Cd = maps.Cu - star.Cu                                        # S -> u - u* = -(K - K*) zp
        radius = closed_loop_radius(problem, K)
        rho = _loop_rho(problem, radius)
        adv, finite = _cost(maps, Cd @ Huu_star @ Cd.transpose(-1, -2), Sigma0, problem.gamma, rho)
        excess = adv / J_star
        inf = torch.full_like(excess, math.inf)
        finite = finite & good
        return CostReport(torch.where(finite, excess, inf), torch.where(finite, J_star + adv, inf), J_star,
                          torch.where(good, radius, inf), good & (radius < 1.0), finite)


def improvement_gap(H_K: torch.Tensor, K: torch.Tensor, zp_moment: torch.Tensor, ninputs: int) -> torch.Tensor:
    """The excess cost of K estimated from data, without a model: ``J(K) / E[min_u Q_K] - 1
    (batch,)``, a lower bound of J(K)/J(K*) - 1 that is tight to second order near K*.

    ``H_K (batch, l, l)``: an evaluated Q-kernel of ``u = -K zp`` (policy evaluation on data),
    ``K (batch, m, nzp)``, ``zp_moment (batch, nzp, nzp)``: ``E[zp zp']`` of the data's windows
    (the initial-state distribution this estimate refers to). ``J(K) = E[zp' [I; -K]' H_K [I; -K]
    zp]``; ``min_u Q_K(zp, u) = zp' (H_pp - H_pu H_uu^-1 H_up) zp``. NaN where H_uu is singular.
    """
    m = ninputs
    Hpp, Hpu, Huu = H_K[:, :-m, :-m], H_K[:, :-m, -m:], H_K[:, -m:, -m:]
    I = torch.eye(K.shape[-1], dtype=K.dtype, device=K.device).expand(K.shape[0], -1, -1)
    T = torch.cat([I, -K], -2)                                      # (batch, l, nzp)
    P_K = T.transpose(-1, -2) @ H_K @ T
    sol, info = torch.linalg.solve_ex(Huu, Hpu.transpose(-1, -2))
    schur = Hpp - Hpu @ sol
    J = (P_K * zp_moment).sum((-2, -1))
    J_min = (schur * zp_moment).sum((-2, -1))
    gap = J / J_min - 1.0
    return torch.where(info == 0, gap, torch.full_like(gap, math.nan))
