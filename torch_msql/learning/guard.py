"""The guard of one physical trajectory (the ``bursts`` schedule).

Value iteration needs no stabilizing policy to converge, but on a plant that cannot be reset the
plant has to survive every intermediate policy it runs, and some of them destabilize it (SPEC
section 6: gamma 0.5, beta 4). The guard is a protection layer between the controller and the
plant, like the over-voltage protection of an inverter: while the learner collects data it
watches the measured output after every step, and once ``|y|`` exceeds the bound in an episode
it *trips*: from that step on the plant of that episode receives ``u = -K_safe zp`` (the last
gain that ran a whole iteration within the bound; K^0 at first) instead of the learner's
command, and the episode stops learning, frozen with the H it had before that iteration and
``K = K_safe``. The others go on. Its report goes into result.json under ``guard``.

The bound is ``learner.guard.max_output`` (output units, volts for the inverter) or, when that
is null, ``learner.guard.factor`` times the size of the reference, ``||Cr|| ||w[0]||`` (the
amplitude, for a sinusoid).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..errors import ConfigError
from ..formatting import json_floats
from .base import IterationInfo, max_abs
from ..system.problem import TrackingProblem
from .status import Status, message
from .probing import reference_size

__all__ = ["GuardSettings", "output_bound", "Guard"]


@dataclass
class GuardSettings:
    """``learner.guard``: the bound ``max_output`` (output units; None: ``factor`` times the size
    of the reference)."""

    max_output: float | None = None
    factor: float = 10.0

    def bound(self, problem: TrackingProblem) -> torch.Tensor:
        """The bound on ``max|y|`` per episode ``(batch,)``."""
        return output_bound(problem, self.max_output, self.factor)


def output_bound(problem: TrackingProblem, max_output: float | None, factor: float) -> torch.Tensor:
    """The guard's bound on ``max|y|`` per episode ``(batch,)``."""
    like = dict(dtype=problem.x0.dtype, device=problem.x0.device)
    if max_output is not None:
        return torch.full((problem.batch,), float(max_output), **like)
    exo = problem.servo.exo if problem.servo is not None else problem.exo   # under servo y is e, of r's size
    size = reference_size(exo)
    if bool((size <= 0).any()):
        raise ConfigError("learner.guard.max_output: the reference is zero, so factor times its size "
                          "is no bound; set learner.guard.max_output (output units)")
    return factor * size


class Guard:
    """The guard of one physical trajectory, a part of the driver
    (``MultistepQLearner(..., guard_bound=...)``, any rule).

    Parameters
    ----------
    problem : TrackingProblem
        The problem whose plant it watches.
    bound : torch.Tensor
        ``(batch,)`` or a scalar: the bound on ``max|y|`` (:func:`output_bound`).
    K : torch.Tensor
        ``(batch, m, nzp)``: the initial gain, the first safe one.

    Attributes
    ----------
    bound : torch.Tensor
        ``(batch,)``: the bound.
    tripped : torch.Tensor
        ``(batch,)`` bool: the episodes it stopped (inactive, reported ``guard_tripped``).
    iteration : torch.Tensor
        ``(batch,)`` long: the iteration in which it tripped (0: never).
    peak : torch.Tensor
        ``(batch,)`` float64: the largest |y| seen while learning.
    K_safe : torch.Tensor
        ``(batch, m, nzp)``: the last gain that ran a whole iteration within the bound.
    K_tripped : torch.Tensor
        ``(batch, m, nzp)``: the gain that was running when it tripped (NaN: never).
    """

    def __init__(self, problem: TrackingProblem, bound: torch.Tensor, K: torch.Tensor):
        batch = problem.batch
        self.problem = problem
        self.bound = bound.to(K.dtype).reshape(-1).expand(batch).clone()
        self.tripped = torch.zeros(batch, dtype=torch.bool, device=K.device)
        self.iteration = torch.zeros(batch, dtype=torch.long)
        self.peak = torch.zeros(batch, dtype=torch.float64)
        self.K_safe = K.clone()
        self.K_tripped = torch.full_like(K, math.nan)   # the gain running when it tripped

    def _watch(self, state, u, noisy, step):
        """The guard as a step hook of the problem: the safe gain's input for tripped episodes,
        and a trip once the measured output exceeds the bound."""
        if bool(self.tripped.any()):
            safe = self.problem.policy(self.K_safe, state)
            u = torch.where(self.tripped.reshape(-1, *([1] * (u.dim() - 1))), safe, u)
        out = step(state, u, noisy)
        y = out[0].window.ybar[..., 0, :]                         # the output measured now
        size = max_abs(y.detach())             # NaN stays NaN in the peak: the status says non_finite
        self.peak = torch.maximum(self.peak, size.cpu().double())
        self.tripped = self.tripped | ~(size <= self.bound)
        return out

    def run(self, learner, iterate) -> IterationInfo:
        """``iterate()`` (one iteration of ``learner``) under the guard's watch; then the episodes
        it tripped in are frozen with the H they had before and ``K = K_safe``."""
        H, K_ran, converged = learner.H.clone(), learner.K.clone(), learner.converged.clone()
        active, tripped = learner.active.clone(), self.tripped.clone()
        with self.problem.step_hook(self._watch):
            info = iterate()
        new = self.tripped & ~tripped
        survived = active & ~self.tripped
        self.K_safe = torch.where(survived.reshape(-1, 1, 1), K_ran, self.K_safe)
        if bool(new.any()):
            learner.H = torch.where(new.reshape(-1, 1, 1), H, learner.H)
            learner.converged = torch.where(new, converged, learner.converged)
            self.iteration[new.cpu()] = info.iteration
            self.K_tripped = torch.where(new.reshape(-1, 1, 1), K_ran, self.K_tripped)
        learner.K = torch.where(self.tripped.reshape(-1, 1, 1), self.K_safe, learner.K)
        return info

    def _finite_peak(self) -> torch.Tensor:
        return torch.isfinite(self.peak)

    def status_flags(self) -> dict:
        """guard_tripped where it tripped; non_finite where it tripped on a NaN or Inf output
        (the plant gave it)."""
        tripped = self.tripped.cpu()
        return {Status.GUARD_TRIPPED: tripped & self._finite_peak(),
                Status.NON_FINITE: tripped & ~self._finite_peak()}

    def describe(self, details: list[dict]) -> None:
        """The messages of the episodes it stopped, in ``details`` (in place)."""
        for b, d in enumerate(details):
            if not bool(self.tripped[b]):
                continue
            j = int(self.iteration[b])
            if d["status"] == Status.NON_FINITE and not math.isfinite(float(self.peak[b])):
                d["message"] = message(
                    Status.NON_FINITE, iteration=j,
                    detail=f"the measured output y (under the policy of iteration {j - 1})",
                    advice="learning stopped and K fell back to the last gain that ran a whole iteration; "
                           "check the plant's step() for the source of the NaN or Inf")
            elif d["status"] == Status.GUARD_TRIPPED:
                d["message"] = message(
                    Status.GUARD_TRIPPED, iteration=j,
                    detail=f"|y| reached {float(self.peak[b]):.3g} > bound {float(self.bound[b]):.3g} "
                           f"(learner.guard) under the policy of iteration {j - 1}; learning stopped and K "
                           "fell back to the last gain that ran a whole iteration within the bound",
                    advice="Use a smaller learner.beta, or a stabilizing learner.initial_gain")

    def report(self) -> dict:
        """result.json's ``guard`` entry."""
        return {"bound": json_floats(self.bound), "tripped": self.tripped.cpu().tolist(),
                "tripped_at_iteration": self.iteration.tolist(),
                "peak_output": json_floats(self.peak), "K_safe": json_floats(self.K_safe),
                "K_tripped": json_floats(self.K_tripped)}

    # the checkpoint keys of the guard's state (those of format 3)
    _KEYS = {"guard_tripped": "tripped", "guard_iteration": "iteration", "guard_peak": "peak",
             "guard_bound": "bound", "K_safe": "K_safe", "K_tripped": "K_tripped"}

    def state_dict(self) -> dict:
        """Its state, under the checkpoint's keys."""
        return {key: getattr(self, attr) for key, attr in self._KEYS.items()}

    def load_state_dict(self, sd: dict) -> None:
        """Restore what :meth:`state_dict` returned (keys a checkpoint lacks stay)."""
        for key, attr in self._KEYS.items():
            if key in sd:
                setattr(self, attr, sd[key])
