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
    part = TrackingProblem(LinearPlant(p.A[idx], p.B[idx], p.C[idx]), Exosystem(e.F[idx], e.w0[idx], e.Cr[idx]),
                           problem.Q[idx], problem.R[idx], problem.gamma[idx], problem.window,
                           problem.x0[idx], check=False)   # a part of a checked problem
    from .servo import carry_servo          # servo imports this module's problem
    return carry_servo(problem, part, idx)


def _padded(width: int) -> int:
    """``width`` rounded up to a multiple of 8 doubles (64 bytes)."""
    return -(-width // 8) * 8


class FusedLoop:
    """The closed loop ``u = -K zp + v`` (``K (batch, m, nzp)``) of a linear plant as one map:
    each :meth:`step` is one batched product, instead of the plant, window, exosystem and policy
    steps of :meth:`TrackingProblem.step`.

    It works on padded states ``s (batch, S, P)``: ``[x; ubar; ybar; wbar; w]`` (D), a slot for
    the probing v (m), zeros up to a multiple of 8 (:meth:`pad`, :meth:`unpad`). One product
    ``s M'`` gives the next padded state, zp and e before the step, and u, so no other product
    accumulates anything; and with every episode's blocks a multiple of 64 bytes each episode's
    numbers are the same at any position in any batch (BLAS kernels round differently on
    differently aligned blocks: measured on odd positions without the padding).

    Noise-free (the learner's noisy steps keep the general path). Agrees with the step by step
    loop to rounding (tests/system/test_fused.py)."""

    def __init__(self, problem: TrackingProblem, K: torch.Tensor):
        Gcl, parts = closed_loop(problem, K)
        batch, D = Gcl.shape[0], Gcl.shape[-1]
        m, nzp, p = parts.Gu.shape[-1], parts.Z.shape[-2], parts.Ce.shape[-2]
        self.D, self.m, self.P = D, m, _padded(D + m)
        # rows: the state's D, then v; columns: next padded state (P), zp (nzp), e (p), u (m)
        cols = _padded(self.P + nzp + p + m)
        MT = torch.zeros(batch, self.P, cols, dtype=Gcl.dtype, device=Gcl.device)
        MT[:, :D, :D] = Gcl.transpose(-1, -2)
        MT[:, D:D + m, :D] = parts.Gu.transpose(-1, -2)
        MT[:, :D, self.P:self.P + nzp] = parts.Z.transpose(-1, -2)
        MT[:, :D, self.P + nzp:self.P + nzp + p] = parts.Ce.transpose(-1, -2)
        MT[:, :D, self.P + nzp + p:self.P + nzp + p + m] = -(parts.Z.transpose(-1, -2) @ K.transpose(-1, -2))
        MT[:, D:D + m, self.P + nzp + p:self.P + nzp + p + m] = torch.eye(m, dtype=Gcl.dtype, device=Gcl.device)
        self.MT, self.sizes = MT, (self.P, nzp, p, m, cols - self.P - nzp - p - m)
        self.Q, self.R = problem.Q, problem.R

    def pad(self, s: torch.Tensor) -> torch.Tensor:
        """``s (batch, *S, D)`` -> the padded ``(batch, *S, P)`` (slot and padding zero)."""
        return torch.nn.functional.pad(s, (0, self.P - self.D))

    def unpad(self, s: torch.Tensor) -> torch.Tensor:
        """The padded ``s (batch, *S, P)`` -> ``(batch, *S, D)``."""
        return s[..., :self.D]

    def zp(self, s: torch.Tensor) -> torch.Tensor:
        """``zp (batch, S, nzp)`` of the padded ``s (batch, S, P)``: the product of :meth:`step`."""
        return torch.split(s @ self.MT, self.sizes, -1)[1]

    def step(self, s: torch.Tensor, v: torch.Tensor | None = None):
        """Padded ``s (batch, S, P)`` (its slot zero), ``v (batch, S, m)`` added to the policy's
        action (None: zero). Returns the next padded state, ``u (batch, S, m)``, ``U (batch, S)``
        and ``zp (batch, S, nzp)`` before the step."""
        if v is not None:
            s = s.clone()
            s[..., self.D:self.D + self.m] = v
        nxt, zp, e, u, _ = torch.split(s @ self.MT, self.sizes, -1)
        # the stage cost elementwise: a small product here would round by its own alignment
        U = _quadratic(e, self.Q) + _quadratic(u, self.R)
        return nxt, u, U, zp


def _quadratic(e: torch.Tensor, W: torch.Tensor) -> torch.Tensor:
    """``e' W e`` for ``e (batch, S, p)``, ``W (batch, p, p)`` -> ``(batch, S)``."""
    return (e.unsqueeze(-1) * W.unsqueeze(1) * e.unsqueeze(-2)).sum((-1, -2))
