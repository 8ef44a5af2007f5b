"""Verdicts on a learned gain that apply to every learner: the noise-free evaluation that blows up,
or a closed loop left unstable where K*'s is stable, is never ``ok``."""

from __future__ import annotations

import math

import torch

from ..formatting import fmt_number as _g
from .probing import reference_size
from .status import Status

__all__ = ["evaluation_limits", "evaluation_verdicts", "add_verdict_notes", "DIVERGENCE_LIMIT"]

DIVERGENCE_LIMIT = 1e6                 # learners without their own learner.divergence_limit


def evaluation_limits(learner, problem) -> list[float]:
    """Per episode the tracking RMS above which the noise-free evaluation counts as blown up:
    ``divergence_limit`` times the size of the signals (value iteration: of the measured signals
    after the warm-up; other learners: of the reference and the initial output)."""
    monitor = learner.monitor
    if monitor is not None:
        return (monitor.scale * monitor.divergence_limit).tolist()
    limit = float(getattr(learner.settings, "divergence_limit", DIVERGENCE_LIMIT))
    # the reference's amplitude, not r[0] (a sine starts at 0); with no reference and x0 = 0,
    # the signals' own units
    ref = reference_size(problem.exo)
    out = problem.plant.output(problem.x0).abs().amax(-1)
    size = torch.maximum(ref, out).detach().cpu().double()
    size = torch.where(size > 0, size, torch.ones_like(size))
    return (limit * size).tolist()


def evaluation_verdicts(tracking_rms: list, limits, *, tracking_rms_star=None, radius=None,
                        radius_star=None) -> tuple[torch.Tensor, list]:
    """The verdicts on the learned gains' evaluation, per episode.

    A learned gain that blows up the noise-free evaluation (tracking RMS not finite or above its
    limit; ``limits``: one per episode or one for all), or whose closed loop is unstable
    (spectral ``radius >= 1``) where K*'s is stable, fails: its episode is never ``ok`` (the
    learner's :meth:`~torch_msql.learning.base.IterativeLearner.status` makes an ok one
    ``diverged``). Applies to every learner. Where K* itself blows up the rollout (a discounted
    optimum need only make sqrt(gamma) radius < 1), the learned gain is not blamed: only a note
    says so.

    Parameters
    ----------
    tracking_rms : list
        Per episode, the learned gain's evaluation RMS (None: not finite).
    limits : float or list
        The RMS above which it counts as blown up (:func:`evaluation_limits`).
    tracking_rms_star, radius, radius_star : list, optional
        Per episode: K*'s RMS, the learned and K*'s closed-loop spectral radii (None: not checked).

    Returns
    -------
    failed : torch.Tensor
        ``(batch,)`` bool: the learned gain failed its evaluation.
    notes : list
        Per episode the text for its message, or None.
    """
    n = len(tracking_rms)
    limits = list(limits) if isinstance(limits, (list, tuple)) else [limits] * n
    rms_star = tracking_rms_star if tracking_rms_star is not None else [None] * n
    rad = radius if radius is not None else [None] * n
    rad_star = radius_star if radius_star is not None else [None] * n

    def blown(v, limit):
        return v is None or not math.isfinite(v) or v > limit

    failed, notes = torch.zeros(n, dtype=torch.bool), [None] * n
    for b, (rms, limit, rs, r, r_star) in enumerate(zip(tracking_rms, limits, rms_star, rad, rad_star)):
        if blown(rms, limit):
            if tracking_rms_star is not None and blown(rs, limit):
                if r_star is not None and r_star < 1.0:     # K* is stable: the plant is at fault
                    notes[b] = (f"the noise-free evaluation fails under K* as well (tracking RMS "
                                f"{_g(rs)}) though K* stabilizes the model (spectral radius "
                                f"{_g(r_star)}): the plant itself gave NaN, Inf or growth there")
                else:
                    notes[b] = (f"the noise-free evaluation grows under K* as well (tracking RMS "
                                f"{_g(rs)}): the discounted optimum does not stabilize this plant, "
                                "only sqrt(gamma) times its closed loop")
                continue
            notes[b] = f"the learned K does not stabilize the noise-free evaluation rollout (tracking RMS {_g(rms)})"
            failed[b] = True
        elif r is not None and r_star is not None and r >= 1.0 > r_star:
            notes[b] = f"the learned K leaves the closed loop unstable (spectral radius {_g(r)}, K*'s {_g(r_star)})"
            failed[b] = True
    return failed, notes


def add_verdict_notes(details: list[dict], failed: torch.Tensor, notes: list, learned: list) -> list[dict]:
    """The verdicts' notes in the messages of ``details`` (in place; returned): where the verdict
    decided the status (``learned[b]``, the learner's own status, was ok), the note is the
    message; elsewhere it is added to it."""
    for b, (d, note) in enumerate(zip(details, notes)):
        if note is None:
            continue
        if bool(failed[b]) and learned[b] == Status.OK:
            d["message"] = note
        else:
            d["message"] += "; " + note
    return details
