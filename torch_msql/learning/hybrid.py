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

from .base import IterationInfo, step_size
from .identifiability import NullSpace
from .lstsq import LstsqResult
from .policy_iteration import PolicyIterationLearner
from .rollouts import Transitions
from .safety import admissible_kernel, eigenvalue_error
from .value_iteration import MultistepQLearner

__all__ = ["PHASES", "HybridIterationInfo", "HybridLearner", "admissible_kernel"]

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


class HybridLearner(MultistepQLearner):
    """Value iteration, then policy iteration once the data show the gain is admissible.

    Same protocol as :class:`MultistepQLearner`. Adds per episode: ``phase (batch,)`` (the
    step the last iteration took, VI or PI), ``switched_at`` (the first iteration that took a
    policy-iteration step, 0: none yet) and ``fallbacks`` (policy-iteration steps whose
    successor failed the test, so value iteration took over again).

    Parameters
    ----------
    *args
        Those of :class:`MultistepQLearner` (its docstring gives their types and shapes), by
        position: ``problem``, ``settings``, ``probing``, ``H0``, ``K0``, ``signal_scale``.
    **kwargs
        The same by name.

    Raises
    ------
    ConfigError
        As :class:`MultistepQLearner`.
    """

    name = "hybrid"

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        batch = self.problem.batch
        self.phase = torch.full((batch,), VI, dtype=torch.long)
        self.switched_at = torch.zeros(batch, dtype=torch.long)
        self.fallbacks = torch.zeros(batch, dtype=torch.long)
        self._evaluating = False
        self._test = None                                  # (admissible, margin) of the last solve

    # -- one iteration ------------------------------------------------------------------------
    def horizon(self) -> int:
        """N_j of value iteration (eq. 30) while an active episode is in it, else 1.

        Returns
        -------
        int
            The steps of each row of the next iteration.
        """
        in_vi = self.active.cpu() & (self.phase == VI)
        return step_size(self.settings.beta, self.iteration) if bool(in_vi.any()) else 1

    def targets(self, data: Transitions) -> tuple[torch.Tensor, torch.Tensor]:
        if self._evaluating:                               # policy evaluation of K^j
            return PolicyIterationLearner.targets(self, data)
        return super().targets(data)

    def solve(self, data: Transitions) -> tuple[torch.Tensor, LstsqResult]:
        """Evaluate K^j and take the value-iteration update, both from ``data``.

        Per episode the evaluated kernel where it passes the admissibility test, else the update.

        Parameters
        ----------
        data : Transitions
            The rows, ``z (batch, rows, l)`` and the pieces of their targets.

        Returns
        -------
        H : torch.Tensor
            ``(batch, l, l)``: the new kernel.
        res : LstsqResult
            The chosen solve's diagnostics, per episode.
        """
        self._evaluating = True
        try:
            H_eval, res_eval = super().solve(data)
            null_eval = self.null
            se = eigenvalue_error(*self.targets(data), H_eval, res_eval.rank)   # the evaluation's rows
        finally:
            self._evaluating = False
        H_vi, res_vi = super().solve(data, self.invariants)     # the same rows: the same invariants
        null_vi = self.null
        ok, margin = admissible_kernel(H_eval, res_eval, null_eval, self.problem.plant.ninputs, se)
        self._test = (ok, margin)
        null = None
        if null_eval is not None or null_vi is not None:
            f = res_vi.theta.shape[-1]
            a = null_eval if null_eval is not None else _full_null(res_eval, f)
            b = null_vi if null_vi is not None else _full_null(res_vi, f)
            null = NullSpace(*(_pick(ok, x, y) for x, y in zip(a, b)))
        self.null = null
        # the invariants come from the rows' z alone, the same for both solves (self.invariants)
        res = LstsqResult(*(None if x is None and y is None else _pick(ok, x, y)
                            for x, y in zip(res_eval._replace(null=None), res_vi._replace(null=None))))
        res = res._replace(null=null)
        return _pick(ok, H_eval, H_vi), res

    def step(self) -> HybridIterationInfo:
        """One iteration, value iteration's or policy iteration's per episode.

        Returns
        -------
        HybridIterationInfo
            :class:`IterationInfo`'s fields and, per episode ``(batch,)``, ``phase`` (the step
            taken), ``admissible`` and ``margin`` (the admissibility test's).
        """
        active = self.active.cpu().clone()
        info = super().step()
        ok, margin = (t.cpu() for t in self._test)
        ok = ok & ~self.failed.cpu()            # no policy-iteration step on data that diverged
        took = torch.where(ok, PI, VI)
        self.fallbacks += (active & (self.phase == PI) & ~ok).long()
        first = active & ok & (self.switched_at == 0)
        self.switched_at = torch.where(first, torch.full_like(self.switched_at, self.iteration),
                                       self.switched_at)
        self.phase = torch.where(active, took, self.phase)
        self.last = HybridIterationInfo(**vars(info), phase=took, admissible=ok, margin=margin)
        return self.last

    def relearn(self, mask: torch.Tensor) -> None:
        """Learn again in some episodes; they also start over in value iteration.

        As the base class; their last phase and switch point belong to the plant before the
        change.

        Parameters
        ----------
        mask : torch.Tensor
            ``(batch,)`` bool: the episodes to learn again.
        """
        super().relearn(mask)
        mask = mask.cpu()
        self.phase = torch.where(mask, torch.full_like(self.phase, VI), self.phase)
        self.switched_at = torch.where(mask, torch.zeros_like(self.switched_at), self.switched_at)
        self.fallbacks = torch.where(mask, torch.zeros_like(self.fallbacks), self.fallbacks)

    # -- reporting ----------------------------------------------------------------------------
    def status_details(self) -> list[dict]:
        """Value iteration's, plus the phase, the switch and the fallbacks per episode.

        Returns
        -------
        list of dict
            ``batch`` records: value iteration's, plus ``phase`` (of the last step),
            ``switched_at`` and ``fallbacks``, and a note on both in the message.
        """
        out = super().status_details()
        for b, d in enumerate(out):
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
        return out

    # -- persistence --------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {**super().state_dict(), "phase": self.phase, "switched_at": self.switched_at,
                "fallbacks": self.fallbacks}

    def load_state_dict(self, sd: dict) -> None:
        super().load_state_dict(sd)
        for key in ("phase", "switched_at", "fallbacks"):
            setattr(self, key, sd[key])
