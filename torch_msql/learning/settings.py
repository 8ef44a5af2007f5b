"""The settings of the Q-kernel learners (the config's ``learner`` section), in one dataclass."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["LearnerSettings"]


@dataclass
class LearnerSettings:
    """Settings of the iterative learners (see the README's config reference).

    The fields are the config's ``learner`` keys of the same names (``schedule``, ``lead`` and
    ``segment``: of ``learner.exploration``).

    Attributes
    ----------
    beta : float
        The step-size rule ``N_j = 1 + floor(beta sqrt(j))`` (eq. 30); 0: one-step value iteration.
    samples : int or None
        Least-squares rows per iteration per episode. None: the paper's 30 where they determine
        the unknowns, else the unknowns plus 10 (``features.default_samples``, filled in by the
        learner).
    max_iterations : int
        The iteration limit.
    tol : float
        Stop an episode when ``max|H^(j+1) - H^j| <= tol max|H^(j+1)|`` (on the part of H the
        data determine; never below what the dtype can reach).
    schedule : str
        Where probing enters: ``window_start``, ``every_step`` or ``bursts``
        (:mod:`.rollouts`).
    rank_rtol : float or None
        None: lost rank from precision (eps max(rows, f) s_max of the scaled features); a number
        overrides it with rank_rtol s_max.
    cond_limit : float
        Condition number of the scaled features above which an episode is flagged
        ``ill_conditioned``.
    divergence_limit : float
        An episode whose measured signals exceed divergence_limit times their size after the
        warm-up is flagged diverged and frozen (instead of running on to Inf).
    restart : bool
        window_start only: start each iteration's behaviour trajectory afresh from x0 and w0,
        and cut it into pieces of ``segment`` rows restarted from x0. The rows are rollouts of
        their own anyway; restarting keeps an intermediate destabilizing policy from compounding
        over iterations (SPEC section 6) and a decaying reference from dying out.
    lead : int or None
        bursts only: probed steps before each window's first action (None: N, the window).
    segment : int or None
        window_start with restart only: rows per behaviour trajectory, restarted from x0 between
        (None: automatic, see :meth:`MultistepQLearner.segment`; 0: one trajectory per iteration).
    estimator : str
        ``lstsq``: least squares on the rows; ``iv``: instrumental variables (:mod:`.instruments`),
        consistent under measurement noise.
    reuse : str
        One-step value iteration only (beta 0, :mod:`.kept_rows`): keep the rows of every
        collection (``all``), of the last N (``window N``) or none (``none``); with kept rows each
        collection is followed by sweeps to the fixed point on them. ``auto``: all where that is
        exact, none elsewhere.
    """

    beta: float = 4.0
    # None: the paper's 30 where they determine the unknowns, else the unknowns plus 10
    # (features.default_samples, filled in by the learner)
    samples: int | None = None
    max_iterations: int = 50
    tol: float = 1e-10
    schedule: str = "window_start"
    # None: lost rank from precision (eps max(rows, f) s_max of the scaled features); a number
    # overrides it with rank_rtol s_max.
    rank_rtol: float | None = None
    cond_limit: float = 1e12
    # An episode whose measured signals exceed divergence_limit times their size after the
    # warm-up is flagged diverged and frozen (instead of running on to Inf).
    divergence_limit: float = 1e6
    # window_start only: start each iteration's behaviour trajectory afresh from x0 and w0,
    # and cut it into pieces of ``segment`` rows restarted from x0. The rows are rollouts of
    # their own anyway; restarting keeps an intermediate destabilizing policy from compounding
    # over iterations (SPEC section 6) and a decaying reference from dying out.
    restart: bool = True
    # bursts only: probed steps before each window's first action (None: N, the window).
    lead: int | None = None
    # window_start with restart only: rows per behaviour trajectory, restarted from x0 between
    # (None: automatic, see MultistepQLearner.segment; 0: one trajectory per iteration).
    segment: int | None = None
    # lstsq: least squares on the rows; iv: instrumental variables (.instruments), consistent
    # under measurement noise.
    estimator: str = "lstsq"
    # one-step value iteration only (beta 0, .kept_rows): keep the rows of every collection
    # ("all"), of the last N ("window N") or none; with kept rows each collection is followed by
    # sweeps to the fixed point on them. auto: all where that is exact, none elsewhere.
    reuse: str = "none"
