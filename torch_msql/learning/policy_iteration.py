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
from .rollouts import Transitions
from .safety import ADMISSIBLE_RTOL, MAX_BACKTRACKS, admissible_kernel, eigenvalue_error
from .status import Status, message
from .value_iteration import MultistepQLearner

__all__ = ["PolicyIterationLearner", "closed_loop_matrix", "closed_loop_radius",
           "check_stabilizing", "ADMISSIBLE_RTOL"]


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


class PolicyIterationLearner(MultistepQLearner):
    """Algorithm 1 (policy iteration on the Q-kernel), one-step data, batched over episodes.

    Same protocol as :class:`MultistepQLearner` (``step``, ``done``, ``H``, ``K``, ``status``,
    ``state_dict``...); ``learner.beta`` is ignored (every row is one step). A gain whose
    evaluated kernel fails the admissibility test is backed off towards the last admissible
    one (:meth:`judge`, :meth:`hold`); episodes whose initial gain fails it are frozen with
    their previous H and K and reported ``not_admissible``. ``K0`` has to stabilize every episode
    (checked from the model by :func:`check_stabilizing` when built through the config or
    :func:`torch_msql.learn`).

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

    name = "policy_iteration"

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.inadmissible = torch.zeros_like(self.converged)

    @property
    def active(self) -> torch.Tensor:
        """``(batch,)`` bool: episodes still learning (not converged, failed or not admissible)."""
        return super().active & ~self.inadmissible

    def horizon(self) -> int:
        """One step per row.

        Returns
        -------
        int
            1.
        """
        return 1

    def targets(self, data: Transitions) -> tuple[torch.Tensor, torch.Tensor]:
        """The policy-evaluation system of the running gain K^j.

        Parameters
        ----------
        data : Transitions
            One-step rows: ``z (batch, rows, l)``, ``cost (batch, rows)``,
            ``zp_end (batch, rows, nzp)``, ``discount (batch,)``.

        Returns
        -------
        Phi : torch.Tensor
            ``(batch, rows, f)``: ``zbar[k] - gamma zbar[k+1]``.
        Y : torch.Tensor
            ``(batch, rows)``: ``U[k]``.
        """
        u_next = -batched_matvec(self.K, data.zp_end)
        z_next = torch.cat([data.zp_end, u_next], -1)
        Phi = quadratic_features(data.z) - data.discount.reshape(-1, 1, 1) * quadratic_features(z_next)
        return Phi, data.cost

    def solve(self, data: Transitions, invariants=None) -> tuple[torch.Tensor, LstsqResult]:
        """The evaluated kernel of the running gain, and the admissibility test on it.

        Parameters
        ----------
        data : Transitions
            One-step rows, ``z (batch, rows, l)`` and the pieces of their targets.
        invariants : Invariants, optional
            Those of ``data.z`` if already computed.

        Returns
        -------
        H : torch.Tensor
            ``(batch, l, l)``: the evaluated kernel.
        res : LstsqResult
            The solve's diagnostics, per episode.
        """
        H, res = super().solve(data, invariants)
        Phi, Y = self.targets(data)
        self._test = admissible_kernel(H, res, self.null, self.problem.plant.ninputs,
                                       eigenvalue_error(Phi, Y, H, res.rank))
        return H, res

    def judge(self, active, ran, grown, H_new, res, size) -> tuple[torch.Tensor, torch.Tensor]:
        """The running gain is unsafe where its loop grows (:meth:`grew`) or its evaluation fails
        the test: with an admissible gain before it, the update is held (:meth:`hold`); the initial
        gain failing the test is not admissible. A gain that passes is safe, its evaluation beside it."""
        ok = self._test[0].to(active.device)
        known = self.safety.known
        grew, growth = self.grew(active, size, self._loop)
        failed = active & ~grew & ~ok
        back = active & (grew & self.restarts | failed) & known
        # K^0 itself: nothing to go back to; it is evaluated again on fresh data (noise can fail
        # one test), and not admissible once it failed MAX_BACKTRACKS + 1 times in a row
        first = failed & ~known
        retry = first & (self.safety.streak.to(first.device) < MAX_BACKTRACKS)
        self.inadmissible |= first & ~retry
        self.safety.keep(active & ~grew & ok, H_new, ran[1])
        margin = self._test[1]
        reasons = {b: growth[b] if bool(grew[b]) else
                   f"the evaluated kernel of the running gain is indefinite (lambda_min / lambda_max "
                   f"{float(margin[b]):.3g}, beyond its statistical margin), so that gain is not admissible"
                   for b in torch.nonzero((back | retry).cpu()).flatten().tolist()}
        self._fraction = self.safety.held(active, back | retry, self.iteration + 1, reasons)
        self._back = back
        return back | first, grown & ~back

    def hold(self, held: torch.Tensor) -> None:
        """Back off in K, halfway towards the last admissible gain; H is that gain's evaluation."""
        if bool(self._back.any()):
            back = self._back.reshape(-1, 1, 1)
            self.K = self.safety.back_off(self._back, self.K, self.safety.K, self._fraction)
            self.H = torch.where(back, self.safety.H, self.H)

    def status_flags(self) -> dict:
        return {**super().status_flags(), Status.NOT_ADMISSIBLE: self.inadmissible.cpu()}

    def status_details(self) -> list[dict]:
        out = super().status_details()
        for d in out:
            if d["status"] == Status.NOT_ADMISSIBLE:
                d["message"] = message(Status.NOT_ADMISSIBLE, detail="the initial gain's evaluation fails "
                                       "the test, H and K are those before it",
                                       advice="Give a stabilizing learner.initial_gain")
        return out

    def state_dict(self) -> dict:
        return {**super().state_dict(), "inadmissible": self.inadmissible}

    def load_state_dict(self, sd: dict) -> None:
        super().load_state_dict(sd)
        self.inadmissible = sd.get("inadmissible", torch.zeros_like(self.converged))
