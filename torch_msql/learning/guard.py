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

__all__ = ["GuardSettings", "output_bound", "GuardedLearner", "guarded"]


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


class GuardedLearner:
    """Mixin for any learner class: ``guarded(MultistepQLearner)(..., guard_bound=...)``.

    Adds per episode ``guard_tripped (batch,)`` bool, ``guard_iteration`` (the iteration in
    which it tripped, 0: never), ``guard_peak`` (largest |y| seen while learning), ``K_safe``
    and ``K_tripped`` (the gain that was running when it tripped; NaN: never); tripped
    episodes are inactive and reported ``guard_tripped``.
    """

    def __init__(self, *args, guard_bound: torch.Tensor, **kwargs):
        super().__init__(*args, **kwargs)
        batch = self.problem.batch
        self.guard_bound = guard_bound.to(self.K.dtype).reshape(-1).expand(batch).clone()
        self.guard_tripped = torch.zeros(batch, dtype=torch.bool, device=self.K.device)
        self.guard_iteration = torch.zeros(batch, dtype=torch.long)
        self.guard_peak = torch.zeros(batch, dtype=torch.float64)
        self.K_safe = self.K.clone()
        self.K_tripped = torch.full_like(self.K, math.nan)   # the gain running when it tripped

    @property
    def active(self) -> torch.Tensor:
        return super().active & ~self.guard_tripped

    def _watch(self, state, u, noisy, step):
        """The guard as a step hook of ``problem``: the safe gain's input for tripped episodes,
        and a trip once the measured output exceeds the bound."""
        if bool(self.guard_tripped.any()):
            safe = self.problem.policy(self.K_safe, state)
            u = torch.where(self.guard_tripped.reshape(-1, *([1] * (u.dim() - 1))), safe, u)
        out = step(state, u, noisy)
        y = out[0].window.ybar[..., 0, :]                         # the output measured now
        size = max_abs(y.detach())             # NaN stays NaN in the peak: the status says non_finite
        self.guard_peak = torch.maximum(self.guard_peak, size.cpu().double())
        self.guard_tripped = self.guard_tripped | ~(size <= self.guard_bound)
        return out

    def step(self) -> IterationInfo:
        H, K_ran, converged = self.H.clone(), self.K.clone(), self.converged.clone()
        active, tripped = self.active.clone(), self.guard_tripped.clone()
        with self.problem.step_hook(self._watch):
            info = super().step()
        new = self.guard_tripped & ~tripped
        survived = active & ~self.guard_tripped
        self.K_safe = torch.where(survived.reshape(-1, 1, 1), K_ran, self.K_safe)
        if bool(new.any()):
            self.H = torch.where(new.reshape(-1, 1, 1), H, self.H)
            self.converged = torch.where(new, converged, self.converged)
            self.guard_iteration[new.cpu()] = info.iteration
            self.K_tripped = torch.where(new.reshape(-1, 1, 1), K_ran, self.K_tripped)
        self.K = torch.where(self.guard_tripped.reshape(-1, 1, 1), self.K_safe, self.K)
        return info

    def _tripped_status(self, b: int) -> Status:
        """A trip on a NaN or Inf output is non_finite (the plant gave it), else guard_tripped."""
        return Status.GUARD_TRIPPED if math.isfinite(float(self.guard_peak[b])) else Status.NON_FINITE

    def status(self) -> list[str]:
        out = super().status()
        return [self._tripped_status(b) if bool(self.guard_tripped[b]) else s for b, s in enumerate(out)]

    def status_details(self) -> list[dict]:
        out = super().status_details()
        for b, d in enumerate(out):
            if bool(self.guard_tripped[b]) and self._tripped_status(b) == Status.NON_FINITE:
                j = int(self.guard_iteration[b])
                d["status"] = Status.NON_FINITE
                d["message"] = message(
                    Status.NON_FINITE, iteration=j,
                    detail=f"the measured output y (under the policy of iteration {j - 1})",
                    advice="learning stopped and K fell back to the last gain that ran a whole iteration; "
                           "check the plant's step() for the source of the NaN or Inf")
            elif bool(self.guard_tripped[b]):
                j = int(self.guard_iteration[b])
                d["status"] = Status.GUARD_TRIPPED
                d["message"] = message(
                    Status.GUARD_TRIPPED, iteration=j,
                    detail=f"|y| reached {float(self.guard_peak[b]):.3g} > bound {float(self.guard_bound[b]):.3g} "
                           f"(learner.guard) under the policy of iteration {j - 1}; learning stopped and K "
                           "fell back to the last gain that ran a whole iteration within the bound",
                    advice="Use a smaller learner.beta, or a stabilizing learner.initial_gain")
        return out

    def result_extras(self) -> dict:
        """The guard's report for result.json."""
        return {"guard": {
            "bound": json_floats(self.guard_bound), "tripped": self.guard_tripped.cpu().tolist(),
            "tripped_at_iteration": self.guard_iteration.tolist(),
            "peak_output": json_floats(self.guard_peak), "K_safe": json_floats(self.K_safe),
            "K_tripped": json_floats(self.K_tripped),
        }}

    def state_dict(self) -> dict:
        return {**super().state_dict(), "guard_tripped": self.guard_tripped,
                "guard_iteration": self.guard_iteration, "guard_peak": self.guard_peak,
                "guard_bound": self.guard_bound, "K_safe": self.K_safe, "K_tripped": self.K_tripped}

    def load_state_dict(self, sd: dict) -> None:
        super().load_state_dict(sd)
        for key in ("guard_tripped", "guard_iteration", "guard_peak", "guard_bound", "K_safe",
                    "K_tripped"):
            if key in sd:
                setattr(self, key, sd[key])


_GUARDED: dict[type, type] = {}


def guarded(cls: type) -> type:
    """``cls`` with the guard mixed in (one class per learner class)."""
    if cls not in _GUARDED:
        _GUARDED[cls] = type(f"Guarded{cls.__name__}", (GuardedLearner, cls),
                             {"__doc__": f"{cls.__name__} on one physical trajectory, guarded."})
    return _GUARDED[cls]
