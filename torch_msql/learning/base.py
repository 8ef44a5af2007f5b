"""The learner contract: what every learner (value iteration, policy iteration, identify, the
critic, BPTT) provides so that one driver runs all of them alike, and the pieces they share."""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from pathlib import Path

import torch

from ..system.problem import LoopState
from ..system.reconstruction import Window
from .rollouts import restart
from .status import Status, any_flag, merge_flags, resolve

__all__ = ["IterationInfo", "IterativeLearner", "step_size", "max_abs", "max_abs_error"]


def max_abs(t: torch.Tensor) -> torch.Tensor:
    """max|t| per episode: ``(batch, ...)`` -> ``(batch,)`` (NaN where the episode has one)."""
    return t.abs().flatten(1).amax(-1)


def max_abs_error(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """max|a - b| per episode: ``(batch, ...)`` -> ``(batch,)``."""
    return max_abs(a - b)


def step_size(beta: float, j: int) -> int:
    """N_j = 1 + floor(beta sqrt(j)) (eq. 30).

    Parameters
    ----------
    beta : float
        The step-size rule's factor (0: one-step value iteration).
    j : int
        The iteration index.

    Returns
    -------
    int
        N_j, the steps of each row's target.
    """
    return 1 + int(math.floor(beta * math.sqrt(j) + 1e-12))


@dataclass
class IterationInfo:
    """What one iteration did: ``N_j`` and, per episode ``(batch,)``, dH, rank, cond and active.

    Attributes
    ----------
    iteration : int
        The iterations run, this one included.
    N_j : int
        The steps of each row's target (eq. 30); BPTT: the rollout horizon.
    dH : torch.Tensor
        ``(batch,)``: max|H^(j+1) - H^j| (NaN where the episode was not updated).
    rank : torch.Tensor
        ``(batch,)``: the rank of the scaled features.
    cond : torch.Tensor
        ``(batch,)``: the condition number of the scaled features.
    active : torch.Tensor
        ``(batch,)`` bool: still learning before this iteration.
    """

    iteration: int
    N_j: int
    dH: torch.Tensor
    rank: torch.Tensor
    cond: torch.Tensor
    active: torch.Tensor


class IterativeLearner(abc.ABC):
    """The contract every learner keeps, so that :func:`torch_msql.run.experiment.run_experiment`
    drives all of them alike (value iteration, policy iteration, identify, critic, BPTT).

    A subclass sets ``problem``, ``settings`` (with ``max_iterations``), ``H (batch, l, l)``
    (NaN where it has none), ``K (batch, m, nzp)``, ``iteration`` (int), and the per-episode
    ``converged``, ``failed`` (bool, ``(batch,)``), ``iterations``, ``transitions`` (long,
    ``(batch,)``, plant steps used while active); it implements :meth:`step`,
    :meth:`status_flags`, :meth:`state_dict` and :meth:`load_state_dict`. The rest has defaults
    to override. The final status is decided here alone (:meth:`status`), from the flags.
    """

    # An EpisodeMonitor (learning.monitor) where the learner keeps one: its signal scale bounds
    # the evaluation rollout, and it knows which directions of H the data determined.
    monitor = None
    # Model rollouts (forward and backward passes) used, for learners that simulate the model
    # (BPTT); None for those that learn from data only.
    evaluations: int | None = None
    # False for learners without a Q-kernel (BPTT): their H, H error and dH are NaN by
    # construction, so the TensorBoard log leaves them out.
    has_kernel: bool = True
    # What IterationInfo.N_j holds, as its TensorBoard tag: the step count N_j (eq. 30) here.
    schedule_tag: str = "schedule/N_j"

    @property
    def active(self) -> torch.Tensor:
        """``(batch,)``: episodes still learning."""
        return ~(self.converged | self.failed)

    @property
    def done(self) -> bool:
        return bool(not self.active.any()) or self.iteration >= self.settings.max_iterations

    @abc.abstractmethod
    def step(self) -> "IterationInfo":
        """One iteration for all still-active episodes."""

    @abc.abstractmethod
    def status_flags(self) -> dict:
        """What applies to each episode: status -> ``(batch,)`` bool (none set: ok)."""

    def status(self, verdict: torch.Tensor | None = None) -> list[Status]:
        """Each episode's status: the most severe of its flags (:func:`.status.resolve`), ok where
        none is set.

        Parameters
        ----------
        verdict : torch.Tensor, optional
            ``(batch,)`` bool: the learned gain failed its evaluation (:mod:`.verdicts`); an
            episode the learner found ok is then diverged (one with a status of its own keeps it).

        Returns
        -------
        list of Status
            ``batch`` entries.
        """
        flags = self.status_flags()
        batch = self.converged.shape[0]
        if verdict is not None:
            verdict = torch.as_tensor(verdict, dtype=torch.bool).cpu() & ~any_flag(batch, flags)
            flags = merge_flags(flags, {Status.DIVERGED: verdict})
        return resolve(batch, flags)

    @abc.abstractmethod
    def state_dict(self) -> dict:
        """Tensors and plain values only: checkpoints load with ``weights_only=True``."""

    @abc.abstractmethod
    def load_state_dict(self, sd: dict) -> None:
        """Restore what :meth:`state_dict` returned."""

    def status_details(self, verdict: torch.Tensor | None = None) -> list[dict]:
        """Per episode: the status (:meth:`status`, with ``verdict``), a one-line message and the
        numbers behind it."""
        return [{"status": s, "message": ""} for s in self.status(verdict)]

    def result_extras(self) -> dict:
        """Entries of the learner's own for result.json (none by default)."""
        return {}

    def attach_run_dir(self, run_dir: str | Path, tensorboard: bool = True) -> None:
        """The run folder, for learners that log on their own (the critic: Lightning); none here."""

    def relearn(self, mask: torch.Tensor) -> None:
        """Learn again from the current H and K in the episodes ``mask (batch,)`` bool (online
        mode, after a plant change): they are no longer converged, and the iteration count starts
        afresh so that ``N_j`` grows from 1 again (eq. 30)."""
        self.converged = self.converged & ~mask.to(self.converged.device)
        self.iteration = 0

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
    # probing; the driver under every rule, the critic) share the following.
    def behaviour_state(self) -> dict:
        s = self.state
        return {"x": s.x, "w": s.w, "window": tuple(s.window), "k": self.k,
                "probing": self.probing.state_dict()}

    def load_behaviour(self, sd: dict) -> None:

        self.state = LoopState(sd["x"], sd["w"], Window(*sd["window"]))
        self.k = int(sd["k"])
        self.probing.load_state_dict(sd["probing"])

    def advance(self, K: torch.Tensor) -> tuple[LoopState, torch.Tensor, LoopState, torch.Tensor]:
        """One step of the behaviour trajectory under ``u = -K zp`` without probing (online mode
        between learning phases; the plant's own noise stays). Returns the state, ``u (batch, m)``,
        the next state and ``U (batch,)``; the trajectory and ``k`` move on."""
        state = self.state
        u = self.problem.policy(K, state)
        nxt, U, _ = self.problem.step(state, u, noisy=True)
        self.state, self.k = nxt, self.k + 1
        return state, u, nxt, U

    def restart_behaviour(self) -> None:
        """x back to x0 and w back to w0, then a fresh window (N probed steps). Restarting the
        reference with the plant keeps every iteration's data alike: a reference left running
        decays (F = 0.9: w -> 0) until its scaled columns are rounding noise."""
        self.state, self.k = restart(self.problem, self.state, self.k, self.probing, keep_w=False)
        self.transitions += self.active.cpu().long() * self.problem.window
