"""The closed loop of a linear plant as one augmented linear map (the fused simulator).

Where the plant is a :class:`LinearPlant` and no step hook stands in between, one step of
:meth:`TrackingProblem.plant_step` is linear in the simulator's whole state and the input:
with ``s = [x; ubar; ybar; wbar; w]`` (``D = n + N(m + p + q) + q``, the window newest first as
in :class:`Window`),

    s[k+1] = G s[k] + Gu u[k],     e[k] = Ce s[k],     zp[k] = Z s[k]

and under ``u = -K zp + v`` the loop is ``s[k+1] = (G - Gu K Z) s[k] + Gu v[k]``. The matrices
are read off the step itself (one basis vector per column), so they are whatever the step
computes, not a second model of it. Plants given any other way keep the step-by-step path
(:func:`fusable`).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .exosystem import Exosystem
from .plant import LinearPlant
from .problem import LoopState, TrackingProblem
from .reconstruction import Window

__all__ = ["fusable", "state_sizes", "flatten_state", "unflatten_state", "StepMap", "step_map",
           "closed_loop", "subproblem", "FusedLoop"]


def fusable(problem: TrackingProblem) -> bool:
    """The step is the linear plant's own: a :class:`LinearPlant` and no step hooks."""
    return isinstance(problem.plant, LinearPlant) and not problem.step_hooks


def state_sizes(problem: TrackingProblem) -> tuple[int, int, int, int, int]:
    """``(n, N m, N p, N q, q)``: the blocks of ``s = [x; ubar; ybar; wbar; w]``."""
    n, m, p = problem.plant.nstates, problem.plant.ninputs, problem.plant.noutputs
    q, N = problem.exo.nstates, problem.window
    return n, N * m, N * p, N * q, q


def flatten_state(state: LoopState) -> torch.Tensor:
    """``LoopState`` with leading dimensions ``(batch, *S)`` -> ``s (batch, *S, D)``."""
    w = state.window
    return torch.cat([state.x, w.ubar.flatten(-2), w.ybar.flatten(-2), w.wbar.flatten(-2), state.w], -1)


def unflatten_state(problem: TrackingProblem, s: torch.Tensor) -> LoopState:
    """Inverse of :func:`flatten_state` for ``s (batch, *S, D)``."""
    n, um, yp, wq, q = state_sizes(problem)
    N = problem.window
    x, ub, yb, wb, w = torch.split(s, (n, um, yp, wq, q), dim=-1)
    lead = s.shape[:-1]
    return LoopState(x, w, Window(ub.reshape(*lead, N, um // N), yb.reshape(*lead, N, yp // N),
                                  wb.reshape(*lead, N, wq // N)))


class StepMap(NamedTuple):
    """One open-loop step: ``G (batch, D, D)``, ``Gu (batch, D, m)``, ``Ce (batch, p, D)``
    (``e = y - r``), ``Z (batch, nzp, D)`` (``zp``)."""

    G: torch.Tensor
    Gu: torch.Tensor
    Ce: torch.Tensor
    Z: torch.Tensor


def step_map(problem: TrackingProblem) -> StepMap:
    """The matrices of one noise-free :meth:`TrackingProblem.plant_step`, read off the step with
    the ``D + m`` basis vectors of ``(s, u)`` as parallel rows (exact: each entry is the step's
    own product with a unit vector)."""
    batch, m = problem.batch, problem.plant.ninputs
    D = sum(state_sizes(problem))
    like = dict(dtype=problem.x0.dtype, device=problem.x0.device)
    E = torch.eye(D + m, **like).expand(batch, D + m, D + m)          # (batch, D + m rows, D + m)
    state = unflatten_state(problem, E[..., :D])
    nxt, _, e = problem.plant_step(state, E[..., D:], False)
    image = flatten_state(nxt).transpose(-1, -2)                        # (batch, D, D + m)
    Z = problem.zp(state)[:, :D].transpose(-1, -2)                      # (batch, nzp, D)
    return StepMap(image[..., :D], image[..., D:], e[:, :D].transpose(-1, -2), Z)


def closed_loop(problem: TrackingProblem, K: torch.Tensor, parts: StepMap | None = None):
    """``(Gcl (batch, D, D), parts)``: the map of one step of ``u = -K zp`` (``K (batch, m, nzp)``)."""
    parts = step_map(problem) if parts is None else parts
    return parts.G - parts.Gu @ (K @ parts.Z), parts


def subproblem(problem: TrackingProblem, idx: torch.Tensor) -> TrackingProblem:
    """The episodes ``idx`` of a problem with a :class:`LinearPlant`, as a problem of their own
    (no hooks, no noise: for noise-free side computations such as the evaluation)."""
    p, e = problem.plant, problem.exo
    return TrackingProblem(LinearPlant(p.A[idx], p.B[idx], p.C[idx]), Exosystem(e.F[idx], e.w0[idx], e.Cr[idx]),
                           problem.Q[idx], problem.R[idx], problem.gamma[idx], problem.window,
                           problem.x0[idx])


class FusedLoop:
    """The closed loop ``u = -K zp + v`` (``K (batch, m, nzp)``) of a linear plant as one map:
    each :meth:`step` is one batched product for the state and one for the input, instead of
    the plant, window, exosystem and policy steps of :meth:`TrackingProblem.step`.

    Noise-free (the learner's noisy steps keep the general path). Agrees with the step by step
    loop to rounding (tests/system/test_fused.py)."""

    def __init__(self, problem: TrackingProblem, K: torch.Tensor):
        Gcl, parts = closed_loop(problem, K)
        self.GclT, self.GuT = Gcl.transpose(-1, -2), parts.Gu.transpose(-1, -2)   # (batch, D, D), (batch, m, D)
        self.ZT, self.CeT = parts.Z.transpose(-1, -2), parts.Ce.transpose(-1, -2)
        self.KT = K.transpose(-1, -2)                                             # (batch, nzp, m)
        self.Q, self.R = problem.Q, problem.R

    def zp(self, s: torch.Tensor) -> torch.Tensor:
        """``s (batch, S, D)`` -> ``zp (batch, S, nzp)``."""
        return s @ self.ZT

    def step(self, s: torch.Tensor, v: torch.Tensor | None = None):
        """``s (batch, S, D)``, ``v (batch, S, m)`` added to the policy's action (None: zero).
        Returns the next state, ``u (batch, S, m)`` and ``U (batch, S)``."""
        u = -(self.zp(s) @ self.KT)
        nxt = s @ self.GclT
        if v is not None:
            u = u + v
            nxt = nxt + v @ self.GuT
        e = s @ self.CeT
        U = ((e @ self.Q) * e).sum(-1) + ((u @ self.R) * u).sum(-1)
        return nxt, u, U
