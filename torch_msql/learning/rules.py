"""The update rules of the iteration driver: what differs between value iteration, policy
iteration, the hybrid and identify-then-design.

The driver (:class:`.value_iteration.MultistepQLearner`) runs one fixed iteration for every
rule: collect rows under the current gain, solve them, adopt or hold the update, apply the
stopping rule, record it in the monitor. A rule is a small strategy object handed to the driver;
it supplies only the parts that differ, each called with the driver it belongs to:

    bind(learner)                     its per-episode state, once, for that driver
    horizon(learner)                  the steps of each row of the next iteration (N_j)
    targets(learner, data)            the least-squares system ``(Phi, Y)`` of the rows
    solve(learner, data)              the new kernel and the solve's diagnostics
    excluded(learner)                 the episodes the rule has stopped (inactive)
    judge(learner, ...)               which updates are adopted (:class:`Adoption`)
    hold(learner, adoption)           what a held episode's H and K become
    finish(learner, active, info)     the iteration's record (a rule may add its own fields)
    status_flags(learner, flags)      the rule's own statuses, resolved with the driver's
    describe(learner, details)        the messages of those statuses
    relearn(learner, mask)            episodes that learn again (online mode)

and its own state (``state_dict``, ``load_state_dict``), which the driver saves beside its own. :class:`ValueIteration`
is eq. 28-33; :mod:`.policy_iteration`, :mod:`.hybrid` and :mod:`torch_msql.baselines.identify`
hold the others. A rule reads the driver's public state (``H``, ``K``, ``problem``, ``safety``,
``null``) and never another rule's.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ..system.plant import batched_matvec
from .base import IterationInfo, step_size
from .features import quadratic_features, quadratic_form
from .rollouts import Transitions
from .safety import NOT_PD_REASON, positive_definite

__all__ = ["Adoption", "UpdateRule", "ValueIteration", "value_iteration_targets"]


class Adoption(NamedTuple):
    """A rule's verdict on one iteration's update, per episode ``(batch,)``.

    Attributes
    ----------
    held : torch.Tensor
        bool: the update is not adopted.
    grown : torch.Tensor
        bool: the behaviour grew past the bound with no safe kernel to go back to (a fault).
    back : torch.Tensor
        bool: the held episodes that back off towards the last safe kernel (their data are not
        recorded either).
    fraction : torch.Tensor
        The back-off fraction of each episode (:meth:`.safety.SafeGain.held`).
    """

    held: torch.Tensor
    grown: torch.Tensor
    back: torch.Tensor
    fraction: torch.Tensor


def value_iteration_targets(learner, data: Transitions) -> tuple[torch.Tensor, torch.Tensor]:
    """The least-squares system of eq. 31-33 for the learner's current H and K.

    Parameters
    ----------
    learner : MultistepQLearner
        Its ``H (batch, l, l)`` and ``K (batch, m, nzp)`` give the targets.
    data : Transitions
        The rows: ``z (batch, rows, l)``, ``cost (batch, rows)``, ``zp_end (batch, rows, nzp)``,
        ``discount (batch,)``.

    Returns
    -------
    Phi : torch.Tensor
        ``(batch, rows, f)``, ``f = l(l+1)/2``: the quadratic features of z.
    Y : torch.Tensor
        ``(batch, rows)``: the targets.
    """
    u_end = -batched_matvec(learner.K, data.zp_end)
    z_end = torch.cat([data.zp_end, u_end], -1)
    Y = data.cost + data.discount.unsqueeze(-1) * quadratic_form(learner.H, z_end)
    return quadratic_features(data.z), Y


class UpdateRule:
    """The contract of a rule, with value iteration's parts as the defaults (see the module).

    Attributes
    ----------
    name : str
        The config's ``learner.method``.
    plain : bool
        The rule solves plain value iteration's least squares: only then may the driver keep
        rows across iterations, factor a log's rows once, drop finished episodes from the batch
        or find the weak directions lazily (each is exact only for those targets).
    """

    name = "value_iteration"
    plain = True

    def bind(self, learner) -> None:
        """Set up the rule's per-episode state for ``learner`` (called once by the driver)."""

    def horizon(self, learner) -> int:
        """N_j of the next iteration (eq. 30): ``1 + floor(beta sqrt(j))``."""
        return step_size(learner.settings.beta, learner.iteration)

    def targets(self, learner, data: Transitions) -> tuple[torch.Tensor, torch.Tensor]:
        """The least-squares system of the rows (:func:`value_iteration_targets`)."""
        return value_iteration_targets(learner, data)

    def solve(self, learner, data: Transitions):
        """The new kernel ``(batch, l, l)`` and the solve's :class:`.lstsq.LstsqResult`: the
        driver's least squares on this rule's targets."""
        return learner.solve(data, targets=self.targets)

    def excluded(self, learner) -> torch.Tensor | None:
        """``(batch,)`` bool: episodes this rule has stopped (None: none)."""
        return None

    def judge(self, learner, active, ran, grown, H_new, res, size, loop) -> Adoption:
        """The update is not adopted where the running gain's data show it unsafe
        (:meth:`~.value_iteration.MultistepQLearner.grew`) and a safe kernel is known, or where
        the new kernel's H_uu is not positive definite; ``grown`` is what is left a fault (no safe
        kernel to go back to). The gain that ran counts as safe where it was not unsafe. Holding
        needs restarted behaviour (window_start with restart): on one trajectory the grown state
        stays, and the guard (bursts) is what protects it."""
        m = learner.problem.plant.ninputs
        safety = learner.safety
        unsafe, growth = learner.grew(active, size, loop)
        back = unsafe & safety.known & learner.restarts
        refused = active & ~unsafe & torch.isfinite(H_new).flatten(1).all(-1) & \
            ~positive_definite(H_new[:, -m:, -m:]) & learner.restarts
        safety.keep(active & ~unsafe, *ran)
        reasons = {b: growth[b] for b in torch.nonzero(back.cpu()).flatten().tolist()}
        reasons.update({b: NOT_PD_REASON for b in torch.nonzero(refused.cpu()).flatten().tolist()})
        fraction = safety.held(active, back | refused, learner.iteration + 1, reasons)
        return Adoption(back | refused, grown & ~back, back, fraction)

    def hold(self, learner, adoption: Adoption) -> None:
        """The episodes that back off: H halfway back to the safe kernel (K its greedy gain); a
        refused update leaves H and K as they ran."""
        if bool(adoption.back.any()):
            learner.H, learner.K = learner.safety.kernel_back_off(adoption.back, learner.H, learner.K,
                                                                  adoption.fraction, learner.problem.plant.ninputs)

    def finish(self, learner, active: torch.Tensor, info: IterationInfo) -> IterationInfo:
        """The iteration's record; ``active (batch,)``: the episodes active before it."""
        return info

    def status_flags(self, learner, flags: dict) -> dict:
        """The rule's own statuses (status -> ``(batch,)`` bool), given the driver's ``flags``."""
        return {}

    def describe(self, learner, details: list[dict]) -> None:
        """Write the messages of the rule's own statuses into ``details`` (in place)."""

    def relearn(self, learner, mask: torch.Tensor) -> None:
        """The episodes ``mask (batch,)`` learn again (online mode, after a plant change)."""

    def state_dict(self) -> dict:
        """The rule's own state, saved beside the driver's (tensors and plain values only)."""
        return {}

    def load_state_dict(self, sd: dict) -> None:
        """Restore the rule's part of a driver's :meth:`state_dict`."""


class ValueIteration(UpdateRule):
    """Multistep Q-learning value iteration (eq. 28-33): the contract's defaults."""
