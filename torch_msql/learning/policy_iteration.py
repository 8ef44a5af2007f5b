"""Policy iteration on the Q-function (the paper's Algorithm 1) from one-step data.

Iteration j evaluates the current policy ``u = -K^j zp`` exactly, from one-step rows:

    z[k]' H^(j+1) z[k] - gamma z[k+1]' H^(j+1) z[k+1] = U[k],   z[k+1] = [zp[k+1]; -K^j zp[k+1]]

(the unknown kernel appears on both sides, so the features are ``zbar[k] - gamma zbar[k+1]``),
then improves it greedily, ``K^(j+1) = (H^(j+1)_uu)^-1 H^(j+1)_u,zp``. Unlike value iteration it
needs an *admissible* (here: stabilizing) initial gain: evaluating a destabilizing policy has
no meaning, and on a physical plant the policy has to be survived as well. That is checked

  * from the model, on the ground-truth side, before anything runs (:func:`check_stabilizing`,
    called by :func:`torch_msql.run.build.build_learner`): a :class:`PlantError` naming
    ``learner.initial_gain``;
  * from the data, as it learns: the Q-kernel of an admissible policy is positive
    semidefinite, so an evaluated kernel with a clearly negative eigenvalue (beyond its
    statistical margin on noisy data: :func:`.safety.admissible_kernel`, the hybrid's test too)
    means the evaluated policy was not admissible. Where an earlier gain passed, the gain backs
    off halfway towards it and is evaluated again on fresh data (:mod:`.safety`; the episode
    ends ``held_gain`` if the last update was held); where the initial gain itself fails, it is
    evaluated again, and after MAX_BACKTRACKS + 1 failures in a row the episode is frozen and
    reported ``not_admissible``.
"""

from __future__ import annotations

import torch

from ..errors import PlantError
from ..system.evaluation import closed_loop_matrix, closed_loop_radius
from ..system.plant import batched_matvec
from ..system.problem import TrackingProblem
from .features import quadratic_features
from .lstsq import LstsqResult
from .probing import Probing
from .rollouts import Transitions
from .rules import Adoption, UpdateRule
from .safety import ADMISSIBLE_RTOL, MAX_BACKTRACKS, admissible_kernel, eigenvalue_error
from .status import Status, message
from .value_iteration import LearnerSettings, MultistepQLearner

__all__ = ["PolicyIteration", "PolicyIterationLearner", "policy_iteration_targets", "closed_loop_matrix",
           "closed_loop_radius", "check_stabilizing", "ADMISSIBLE_RTOL"]


def check_stabilizing(problem: TrackingProblem, K: torch.Tensor, key: str = "learner.initial_gain"):
    """Raise :class:`PlantError` naming ``key`` unless ``u = -K zp`` stabilizes every episode.

    Stabilizing means spectral radius below 1, stricter than the discounted admissibility
    ``sqrt(gamma) radius < 1`` that the mathematics of a discounted cost would accept: the
    plant has to survive the policy that is being evaluated on it.
    """
    radius = closed_loop_radius(problem, K).cpu()
    bad = torch.nonzero(~(radius < 1.0)).flatten().tolist()
    if bad:
        b = bad[0]
        zero = bool((K[b] == 0).all())
        if zero and problem.servo is not None:
            what = ("K0 = 0 (the default): under cost.formulation servo the internal model's modes (the "
                    "reference's, on the unit circle) then run open loop")
        elif zero:
            what = "K0 = 0 (the default), so the plant runs open loop and is itself unstable"
        else:
            what = "this gain does not stabilize the plant"
        raise PlantError(
            f"{key}: policy_iteration needs a stabilizing initial gain, but u = -K0 zp gives a "
            f"closed-loop spectral radius of {float(radius[b]):.4f} >= 1 in episode {b} "
            f"({len(bad)} of {problem.batch} episode(s)): {what}. Give a stabilizing "
            f"{key}, or use learner.method: value_iteration, which needs none")


def policy_iteration_targets(learner, data: Transitions) -> tuple[torch.Tensor, torch.Tensor]:
    """The policy-evaluation system of the learner's running gain K^j.

    Parameters
    ----------
    learner : MultistepQLearner
        Its ``K (batch, m, nzp)`` is the policy evaluated.
    data : Transitions
        Rows: ``z (batch, rows, l)``, ``cost (batch, rows)``, ``zp_end (batch, rows, nzp)``,
        ``discount (batch,)``.

    Returns
    -------
    Phi : torch.Tensor
        ``(batch, rows, f)``: ``zbar[k] - gamma zbar[k+1]``.
    Y : torch.Tensor
        ``(batch, rows)``: ``U[k]``.
    """
    u_next = -batched_matvec(learner.K, data.zp_end)
    z_next = torch.cat([data.zp_end, u_next], -1)
    Phi = quadratic_features(data.z) - data.discount.reshape(-1, 1, 1) * quadratic_features(z_next)
    return Phi, data.cost


class PolicyIteration(UpdateRule):
    """Algorithm 1 (policy iteration on the Q-kernel) as a rule of the driver: one-step rows
    (``learner.beta`` is ignored), the evaluated kernel as the update, and the admissibility test
    on it deciding adoption. A gain whose evaluated kernel fails the test is backed off towards
    the last admissible one (:meth:`judge`, :meth:`hold`); episodes whose initial gain fails it
    are frozen with their previous H and K and reported ``not_admissible``.

    Attributes
    ----------
    inadmissible : torch.Tensor
        ``(batch,)`` bool: the episodes whose initial gain failed the test (stopped).
    test : tuple or None
        ``(admissible (batch,), margin (batch,))`` of the last solve.
    """

    name = "policy_iteration"
    plain = False

    def __init__(self):
        self.inadmissible = None
        self.test = None

    def bind(self, learner) -> None:
        self.inadmissible = torch.zeros_like(learner.converged)

    def horizon(self, learner) -> int:
        """One step per row."""
        return 1

    def targets(self, learner, data: Transitions) -> tuple[torch.Tensor, torch.Tensor]:
        """:func:`policy_iteration_targets`."""
        return policy_iteration_targets(learner, data)

    def excluded(self, learner) -> torch.Tensor | None:
        return self.inadmissible

    def solve(self, learner, data: Transitions, invariants=None) -> tuple[torch.Tensor, LstsqResult]:
        """The evaluated kernel of the running gain ``(batch, l, l)``, its solve's diagnostics,
        and the admissibility test on it (:attr:`test`)."""
        Phi, Y = self.targets(learner, data)            # once: the solve and the test's error
        H, res = learner.solve(data, invariants, targets=lambda *_: (Phi, Y))
        self.test = admissible_kernel(H, res, learner.null, learner.problem.plant.ninputs,
                                      eigenvalue_error(Phi, Y, H, res.rank))
        return H, res

    def judge(self, learner, active, ran, grown, H_new, res, size, loop) -> Adoption:
        """The running gain is unsafe where its loop grows (``learner.grew``) or its evaluation
        fails the test: with an admissible gain before it, the update is held (:meth:`hold`); the
        initial gain failing the test is not admissible. A gain that passes is safe, its
        evaluation beside it."""
        safety = learner.safety
        ok = self.test[0].to(active.device)
        known = safety.known
        grew, growth = learner.grew(active, size, loop)
        failed = active & ~grew & ~ok
        back = active & (grew & learner.restarts | failed) & known
        # K^0 itself: nothing to go back to; it is evaluated again on fresh data (noise can fail
        # one test), and not admissible once it failed MAX_BACKTRACKS + 1 times in a row
        first = failed & ~known
        retry = first & (safety.streak.to(first.device) < MAX_BACKTRACKS)
        self.inadmissible |= first & ~retry
        safety.keep(active & ~grew & ok, H_new, ran[1])
        margin = self.test[1]
        reasons = {b: growth[b] if bool(grew[b]) else
                   f"the evaluated kernel of the running gain is indefinite (lambda_min / lambda_max "
                   f"{float(margin[b]):.3g}, beyond its statistical margin), so that gain is not admissible"
                   for b in torch.nonzero((back | retry).cpu()).flatten().tolist()}
        fraction = safety.held(active, back | retry, learner.iteration + 1, reasons)
        return Adoption(back | first, grown & ~back, back, fraction)

    def hold(self, learner, adoption: Adoption) -> None:
        """Back off in K, halfway towards the last admissible gain; H is that gain's evaluation."""
        if bool(adoption.back.any()):
            back = adoption.back.reshape(-1, 1, 1)
            learner.K = learner.safety.back_off(adoption.back, learner.K, learner.safety.K, adoption.fraction)
            learner.H = torch.where(back, learner.safety.H, learner.H)

    def status_flags(self, learner, flags: dict) -> dict:
        return {Status.NOT_ADMISSIBLE: self.inadmissible.cpu()}

    def describe(self, learner, details: list[dict]) -> None:
        for d in details:
            if d["status"] == Status.NOT_ADMISSIBLE:
                d["message"] = message(Status.NOT_ADMISSIBLE, detail="the initial gain's evaluation fails "
                                       "the test, H and K are those before it",
                                       advice="Give a stabilizing learner.initial_gain")

    def state_dict(self) -> dict:
        return {"inadmissible": self.inadmissible}

    def load_state_dict(self, sd: dict) -> None:
        self.inadmissible = sd.get("inadmissible", torch.zeros_like(self.inadmissible))


def PolicyIterationLearner(problem: TrackingProblem, settings: LearnerSettings, probing: Probing | None,
                           *args, **kwargs) -> MultistepQLearner:
    """The driver with the :class:`PolicyIteration` rule: Algorithm 1, one-step data, batched
    over episodes.

    ``K0`` has to stabilize every episode (checked from the model by :func:`check_stabilizing`
    when built through the config or :func:`torch_msql.learn`).

    Parameters
    ----------
    problem, settings, probing
        As :class:`MultistepQLearner`'s (its docstring gives their types and shapes).
    *args, **kwargs
        Its ``H0``, ``K0``, ``signal_scale`` (by position too) and ``guard_bound``.

    Returns
    -------
    MultistepQLearner
        ``rule`` a fresh :class:`PolicyIteration`.

    Raises
    ------
    ConfigError
        As :class:`MultistepQLearner`.
    """
    return MultistepQLearner(problem, settings, probing, *args, rule=PolicyIteration(), **kwargs)
