"""The learner contract: what every learner (value iteration, policy iteration, identify, the
critic, BPTT) provides so that one driver runs all of them alike, and the pieces they share."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..system.problem import LoopState
from ..system.reconstruction import Window
from .rollouts import restart

__all__ = ["IterationInfo", "IterativeLearner", "step_size"]


def step_size(beta: float, j: int) -> int:
    """N_j = 1 + floor(beta sqrt(j)) (eq. 30)."""
    return 1 + int(math.floor(beta * math.sqrt(j) + 1e-12))


@dataclass
class IterationInfo:
    """What one iteration did: ``N_j`` and, per episode ``(batch,)``: ``dH`` = max|H^(j+1) - H^j|,
    ``rank`` and ``cond`` of the scaled features, and ``active`` (still learning before it)."""

    iteration: int
    N_j: int
    dH: torch.Tensor
    rank: torch.Tensor
    cond: torch.Tensor
    active: torch.Tensor


class IterativeLearner:
    """The contract every learner keeps, so that :func:`torch_msql.train.run_experiment` drives
    all of them alike (value iteration, policy iteration, identify, critic, BPTT).

    A subclass sets ``problem``, ``settings`` (with ``max_iterations``), ``H (batch, l, l)``
    (NaN where it has none), ``K (batch, m, nzp)``, ``iteration`` (int), and the per-episode
    ``converged``, ``failed`` (bool, ``(batch,)``), ``iterations``, ``transitions`` (long,
    ``(batch,)``, plant steps used while active); it implements :meth:`step` (one iteration for
    all still-active episodes, returning an :class:`IterationInfo`), ``status()`` (one of
    :data:`torch_msql.status.STATUSES` per episode), ``state_dict()`` and
    ``load_state_dict()`` (tensors and plain values only: checkpoints load with
    ``weights_only=True``). Optional: ``status_details()`` and ``result_extras()``.
    """

    @property
    def active(self) -> torch.Tensor:
        """``(batch,)``: episodes still learning."""
        return ~(self.converged | self.failed)

    @property
    def done(self) -> bool:
        return bool(not self.active.any()) or self.iteration >= self.settings.max_iterations

    def step(self) -> "IterationInfo":
        raise NotImplementedError

    # -- shared pieces of state_dict / load_state_dict ------------------------------------------
    _PROGRESS = ("K", "iteration", "converged", "failed", "iterations", "transitions")

    def progress_state(self) -> dict:
        """K and the per-episode progress counters, under their attribute names."""
        return {name: getattr(self, name) for name in self._PROGRESS}

    def load_progress(self, sd: dict) -> None:
        for name in self._PROGRESS:
            setattr(self, name, sd[name])
        self.iteration = int(self.iteration)

    # Learners that collect data from a behaviour trajectory (attributes problem, state, k,
    # probing; value iteration and its subclasses, the critic) share the following.
    def behaviour_state(self) -> dict:
        s = self.state
        return {"x": s.x, "w": s.w, "window": tuple(s.window), "k": self.k,
                "probing": self.probing.state_dict()}

    def load_behaviour(self, sd: dict) -> None:

        self.state = LoopState(sd["x"], sd["w"], Window(*sd["window"]))
        self.k = int(sd["k"])
        self.probing.load_state_dict(sd["probing"])

    def restart_behaviour(self) -> None:
        """x back to x0 and w back to w0, then a fresh window (N probed steps). Restarting the
        reference with the plant keeps every iteration's data alike: a reference left running
        decays (F = 0.9: w -> 0) until its scaled columns are rounding noise."""
        self.state, self.k = restart(self.problem, self.state, self.k, self.probing, keep_w=False)
        self.transitions += self.active.cpu().long() * self.problem.window
