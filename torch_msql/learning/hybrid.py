"""Hybrid learner: value iteration until the data say the current gain is admissible, then policy
iteration from it (issue 11). Model-free, from any initial gain, batched over episodes.

Every iteration j collects one data set under the current gain ``K^j`` (behaviour ``-K^j zp``
plus probing; the branches of the ``window_start`` schedule follow ``K^j``) and solves two
least squares on it, per episode:

  * policy evaluation of ``K^j`` (the multistep Bellman equation of ``Q^(K^j)``; the unknown
    kernel on both sides, as in :mod:`torch_msql.learning.policy_iteration`), and
  * the value-iteration update of eq. 28.

The admissibility test reads only the evaluated kernel, never the model: ``K^j`` counts as
admissible (``sqrt(gamma) (closed loop)`` stable) when the evaluation is finite, determines the
gain, and its kernel is positive semidefinite (to within the statistical margin of its
smallest eigenvalue on noisy data) with ``Huu`` positive definite: :func:`.safety.admissible_kernel`,
the same test as policy iteration's. That is the
Lyapunov test: the discounted Lyapunov equation of a policy that is not admissible has no
positive semidefinite solution (the cost sees every mode, since R > 0 and (A, C) is
observable), while an admissible policy's Q-kernel is. An episode whose ``K^j`` passes takes
the evaluated kernel (a policy-iteration step, ``K^(j+1) = Huu^-1 Hu,zp``); one that fails
takes the value-iteration update. So the first iterations on an open-loop unstable plant are
value iteration, then, once the gain is admissible, policy iteration converges quadratically;
a policy-iteration step whose evaluation fails the test (noise) falls back to value iteration.

The horizon of an iteration is the step-size rule's ``N_j`` while any active episode is in
value iteration, and 1 once all are in policy iteration (one-step rows are enough to evaluate a
policy, and cheapest). Policy evaluation holds for any horizon, so an episode in policy
iteration beside one in value iteration just evaluates with the longer rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..system.problem import TrackingProblem
from .base import IterationInfo, step_size
from .identifiability import NullSpace
from .lstsq import LstsqResult
from .policy_iteration import policy_iteration_targets
from .probing import Probing
from .rollouts import Transitions
from .rules import UpdateRule, value_iteration_targets
from .safety import admissible_kernel, eigenvalue_error
from .value_iteration import LearnerSettings, MultistepQLearner

__all__ = ["PHASES", "HybridIterationInfo", "Hybrid", "HybridLearner", "admissible_kernel"]

VI, PI = 0, 1
PHASES = ("value_iteration", "policy_iteration")   # indexed by the phase codes VI, PI


@dataclass
class HybridIterationInfo(IterationInfo):
    """:class:`IterationInfo` plus, per episode ``(batch,)``: ``phase`` (the step it took: VI or
    PI), ``admissible`` (the data-side test on the gain the data were collected under) and
    ``margin`` (smallest over largest eigenvalue of its evaluated kernel: >= 0 admissible)."""

    phase: torch.Tensor
    admissible: torch.Tensor
    margin: torch.Tensor

    def history(self) -> dict:
        """This iteration's entries of result.json's history (inactive episodes: None)."""
        act = self.active.cpu().tolist()
        margin = self.margin.detach().cpu().double().tolist()
        return {
            "phase": [PHASES[p] if a else None for p, a in zip(self.phase.cpu().tolist(), act)],
            "admissible": [bool(v) if a else None for v, a in zip(self.admissible.cpu().tolist(), act)],
            "admissibility_margin": [v if a and math.isfinite(v) else None for v, a in zip(margin, act)],
        }


def _pick(take: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per episode ``a`` where ``take (batch,)`` else ``b`` (same shapes, batch first)."""
    return torch.where(take.to(a.device).reshape(-1, *([1] * (a.dim() - 1))), a, b)


def _full_null(res: LstsqResult, f: int) -> NullSpace:
    """The :class:`NullSpace` of a solve in which no episode lost rank."""
    batch, device = res.theta.shape[0], res.theta.device
    return NullSpace(torch.zeros(batch, f, f, dtype=res.theta.dtype, device=device),
                     torch.zeros(batch, dtype=torch.long, device=device),
                     torch.ones(batch, dtype=torch.bool, device=device))


class Hybrid(UpdateRule):
    """Value iteration, then policy iteration once the data show the gain is admissible: a rule
    of the driver.

    Attributes
    ----------
    phase : torch.Tensor
        ``(batch,)`` long: the step the last iteration took, VI or PI.
    switched_at : torch.Tensor
        ``(batch,)`` long: the first iteration that took a policy-iteration step (0: none yet).
    fallbacks : torch.Tensor
        ``(batch,)`` long: policy-iteration steps whose successor failed the test, so value
        iteration took over again.
    test : tuple or None
        ``(admissible (batch,), margin (batch,))`` of the last solve's evaluation.
    """

    name = "hybrid"
    plain = False

    def __init__(self):
        self.phase = self.switched_at = self.fallbacks = None
        self.test = None

    def bind(self, learner) -> None:
        batch = learner.problem.batch
        self.phase = torch.full((batch,), VI, dtype=torch.long)
        self.switched_at = torch.zeros(batch, dtype=torch.long)
        self.fallbacks = torch.zeros(batch, dtype=torch.long)

    def horizon(self, learner) -> int:
        """N_j of value iteration (eq. 30) while an active episode is in it, else 1."""
        in_vi = learner.active.cpu() & (self.phase == VI)
        return step_size(learner.settings.beta, learner.iteration) if bool(in_vi.any()) else 1

    def solve(self, learner, data: Transitions) -> tuple[torch.Tensor, LstsqResult]:
        """Evaluate K^j and take the value-iteration update, both from ``data``; per episode the
        evaluated kernel ``(batch, l, l)`` where it passes the admissibility test, else the update,
        and the chosen solve's diagnostics."""
        Phi, Y = policy_iteration_targets(learner, data)   # once: the evaluation and its test's error
        H_eval, res_eval = learner.solve(data, targets=lambda *_: (Phi, Y))
        null_eval = learner.null
        se = eigenvalue_error(Phi, Y, H_eval, res_eval.rank)
        H_vi, res_vi = learner.solve(data, learner.invariants, targets=value_iteration_targets)  # the same invariants
        null_vi = learner.null
        ok, margin = admissible_kernel(H_eval, res_eval, null_eval, learner.problem.plant.ninputs, se)
        self.test = (ok, margin)
        null = None
        if null_eval is not None or null_vi is not None:
            f = res_vi.theta.shape[-1]
            a = null_eval if null_eval is not None else _full_null(res_eval, f)
            b = null_vi if null_vi is not None else _full_null(res_vi, f)
            null = NullSpace(*(_pick(ok, x, y) for x, y in zip(a, b)))
        learner.null = null
        # the invariants come from the rows' z alone, the same for both solves (learner.invariants)
        res = LstsqResult(*(None if x is None and y is None else _pick(ok, x, y)
                            for x, y in zip(res_eval._replace(null=None), res_vi._replace(null=None))))
        res = res._replace(null=null)
        return _pick(ok, H_eval, H_vi), res

    def finish(self, learner, active: torch.Tensor, info: IterationInfo) -> HybridIterationInfo:
        """The iteration's record with, per episode, the step taken (``phase``) and the test's
        ``admissible`` and ``margin``; the phases, switch points and fallbacks move on."""
        ok, margin = (t.cpu() for t in self.test)
        ok = ok & ~learner.failed.cpu()            # no policy-iteration step on data that diverged
        took = torch.where(ok, PI, VI)
        self.fallbacks += (active & (self.phase == PI) & ~ok).long()
        first = active & ok & (self.switched_at == 0)
        self.switched_at = torch.where(first, torch.full_like(self.switched_at, learner.iteration),
                                       self.switched_at)
        self.phase = torch.where(active, took, self.phase)
        return HybridIterationInfo(**vars(info), phase=took, admissible=ok, margin=margin)

    def relearn(self, learner, mask: torch.Tensor) -> None:
        """The episodes ``mask`` start over in value iteration: their last phase and switch point
        belong to the plant before the change."""
        mask = mask.cpu()
        self.phase = torch.where(mask, torch.full_like(self.phase, VI), self.phase)
        self.switched_at = torch.where(mask, torch.zeros_like(self.switched_at), self.switched_at)
        self.fallbacks = torch.where(mask, torch.zeros_like(self.fallbacks), self.fallbacks)

    def describe(self, learner, details: list[dict]) -> None:
        """Adds ``phase`` (of the last step), ``switched_at`` and ``fallbacks`` to each record, and
        a note on both in the message."""
        for b, d in enumerate(details):
            j0, falls = int(self.switched_at[b]), int(self.fallbacks[b])
            if j0:
                note = (f"value iteration for {j0 - 1} iteration(s), then policy iteration from "
                        f"iteration {j0} (the evaluated kernel of K^{j0 - 1} passed the admissibility test)")
            else:
                note = "value iteration throughout (no gain passed the admissibility test)"
            if falls:
                note += f"; {falls} fallback(s) to value iteration"
            d.update(phase=PHASES[int(self.phase[b])], switched_at=j0, fallbacks=falls)
            d["message"] += "; " + note

    def state_dict(self) -> dict:
        return {"phase": self.phase, "switched_at": self.switched_at, "fallbacks": self.fallbacks}

    def load_state_dict(self, sd: dict) -> None:
        for key in ("phase", "switched_at", "fallbacks"):
            setattr(self, key, sd[key])


def HybridLearner(problem: TrackingProblem, settings: LearnerSettings, probing: Probing | None,
                  *args, **kwargs) -> MultistepQLearner:
    """The driver with the :class:`Hybrid` rule: value iteration, then policy iteration once the
    data show the gain is admissible.

    Parameters
    ----------
    problem, settings, probing
        As :class:`MultistepQLearner`'s (its docstring gives their types and shapes).
    *args, **kwargs
        Its ``H0``, ``K0``, ``signal_scale`` (by position too) and ``guard_bound``.

    Returns
    -------
    MultistepQLearner
        ``rule`` a fresh :class:`Hybrid`; its ``step`` returns :class:`HybridIterationInfo`.

    Raises
    ------
    ConfigError
        As :class:`MultistepQLearner`.
    """
    return MultistepQLearner(problem, settings, probing, *args, rule=Hybrid(), **kwargs)
