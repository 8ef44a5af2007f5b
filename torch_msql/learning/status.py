"""Per-episode status of a learner, with the numbers behind it and a one-line message.

Every learner reports one :class:`Status` per episode. The values are declared in their fixed
precedence, the most severe first: when several apply to one episode (a divergence that also
left NaN behind), the first one wins (:func:`resolve`). A learner only flags what applies
(``status_flags``: status -> ``(batch,)`` bool, its parts' merged by :func:`merge_flags`); the
one decision is :meth:`torch_msql.learning.base.IterativeLearner.status`. Each value has one message template
(:data:`MESSAGES`, filled by :func:`message`); a learner supplies only the numbers and the
learner-specific detail and advice.

    guard_tripped     the guard of one physical trajectory stopped the episode (learner.guard)
    not_admissible    policy iteration evaluated a policy that is not stabilizing
    diverged          the behaviour signals outgrew divergence_limit times their initial size
                      (an intermediate policy destabilizes the plant), or the learned gain does
                      not stabilize the noise-free evaluation rollout
    non_finite        NaN or Inf in the data or the solution
    rank_deficient    the data do not determine K (no or too little excitation)
    precision_limited the working precision (float32) cannot resolve the problem; float64 can
    ill_conditioned   the determined part of the features is worse conditioned than cond_limit
    held_gain         the last update was not adopted: the data showed the gain it would run (or
                      the one running) unsafe, so the learner backed off towards, or holds, the
                      last safe gain (learning/safety.py), and it did not converge
    not_converged     the stopping rule did not fire within max_iterations
    ok                converged (H may be undetermined along exact invariants of the data,
                      which do not reach K; they are listed)

An episode that diverges or turns non-finite is frozen with the H and K of its last good
iteration; the others in the batch go on. Value iteration's per-episode record is
:class:`~.monitor.EpisodeMonitor`; the verdicts on the learned gain's evaluation, which apply to
every learner, are in :mod:`.verdicts`.
"""

from __future__ import annotations

import enum

import torch

__all__ = ["Status", "STATUSES", "PRECEDENCE", "MESSAGES", "resolve", "merge_flags", "any_flag", "worst", "message"]


class Status(enum.StrEnum):
    """One episode's outcome; str-valued (``Status.OK == "ok"``, written as ``"ok"`` in JSON).

    Declared in precedence order, the most severe first: where several apply to one episode,
    the first one wins (:func:`resolve`).

    Attributes
    ----------
    GUARD_TRIPPED : str
        The guard of one physical trajectory stopped the episode (learner.guard).
    NOT_ADMISSIBLE : str
        Policy iteration evaluated a policy that is not stabilizing.
    DIVERGED : str
        The behaviour signals outgrew divergence_limit times their initial size, or the learned
        gain does not stabilize the noise-free evaluation rollout.
    NON_FINITE : str
        NaN or Inf in the data or the solution.
    RANK_DEFICIENT : str
        The data do not determine K (no or too little excitation).
    PRECISION_LIMITED : str
        The working precision (float32) cannot resolve the problem; float64 can.
    ILL_CONDITIONED : str
        The determined part of the features is worse conditioned than cond_limit.
    HELD_GAIN : str
        The last update was not adopted (the data showed a gain unsafe) and the episode did not
        converge.
    NOT_CONVERGED : str
        The stopping rule did not fire within max_iterations.
    OK : str
        Converged.
    """

    GUARD_TRIPPED = "guard_tripped"
    NOT_ADMISSIBLE = "not_admissible"
    DIVERGED = "diverged"
    NON_FINITE = "non_finite"
    RANK_DEFICIENT = "rank_deficient"
    PRECISION_LIMITED = "precision_limited"
    ILL_CONDITIONED = "ill_conditioned"
    HELD_GAIN = "held_gain"
    NOT_CONVERGED = "not_converged"
    OK = "ok"


STATUSES = tuple(s.value for s in Status)
PRECEDENCE = {s: rank for rank, s in enumerate(Status)}

# One template per status; a learner fills ``iteration`` (last active iteration), ``detail``
# (what it measured) and ``advice`` (what to change), and the numbers some templates name.
MESSAGES = {
    Status.GUARD_TRIPPED: "the guard tripped in iteration {iteration}: {detail}. {advice}",
    Status.NOT_ADMISSIBLE: "the evaluated Q-kernel is indefinite, so the policy being evaluated was "
                           "not admissible (not stabilizing); {detail}. {advice}",
    Status.DIVERGED: "{detail} in iteration {iteration}. {advice}",
    Status.NON_FINITE: "NaN or Inf in {detail} in iteration {iteration}; {advice}",
    Status.RANK_DEFICIENT: "the data do not determine K at iteration {iteration}: {detail}. {advice}",
    Status.PRECISION_LIMITED: "{dtype} cannot resolve this problem at iteration {iteration}: {detail}. "
                              "{advice}",
    Status.ILL_CONDITIONED: "condition number {cond} of the scaled features exceeds learner.cond_limit "
                            "{cond_limit} at iteration {iteration}; H and K may be inaccurate: {advice}",
    Status.HELD_GAIN: "the update of iteration {iteration} was not adopted: {detail}. {advice}",
    Status.NOT_CONVERGED: "not converged in {iteration} iterations: {detail}; {advice}",
    Status.OK: "converged at iteration {iteration} ({detail})",
}


def message(status: Status, **fields) -> str:
    """The one-line message of ``status``, its template filled with ``fields``."""
    text = MESSAGES[Status(status)].format(**fields)
    return text.replace(". .", ".").replace("; .", ".").strip().rstrip(";:. ")


def resolve(batch: int, flags: dict) -> list[Status]:
    """Per episode the first status in precedence whose ``flags[status] (batch,)`` is True;
    OK where none is."""
    out = [Status.OK] * batch
    for status in sorted(flags, key=PRECEDENCE.get, reverse=True):
        flag = flags[status]
        for b in torch.nonzero(torch.as_tensor(flag).cpu().reshape(-1)).flatten().tolist():
            out[b] = status
    return out


def merge_flags(*parts: dict) -> dict:
    """The union of several ``{status: (batch,) bool}``, or-ed where two name the same status."""
    out: dict = {}
    for part in parts:
        for status, flag in part.items():
            flag = torch.as_tensor(flag).cpu()
            out[status] = out[status] | flag if status in out else flag
    return out


def any_flag(batch: int, flags: dict) -> torch.Tensor:
    """``(batch,)`` bool: episodes with some status flagged (resolved to other than ok)."""
    out = torch.zeros(batch, dtype=torch.bool)
    for flag in flags.values():
        out = out | torch.as_tensor(flag).cpu().reshape(-1)
    return out


def worst(a: Status, b: Status) -> Status:
    """The more severe of two statuses."""
    return min(Status(a), Status(b), key=PRECEDENCE.get)
