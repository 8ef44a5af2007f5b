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
  * from the data, as it learns: the Q-kernel of a stabilizing policy is positive
    semidefinite, so an evaluated kernel with a clearly negative eigenvalue means the evaluated
    policy was not admissible; that episode is frozen and reported ``not_admissible``.
"""

from __future__ import annotations

import torch

from ..errors import PlantError
from ..system.evaluation import closed_loop_matrix, closed_loop_radius
from ..system.plant import batched_matvec
from ..system.problem import TrackingProblem
from .base import IterationInfo
from .features import quadratic_features
from .rollouts import Transitions
from .status import Status, message
from .value_iteration import MultistepQLearner

__all__ = ["PolicyIterationLearner", "closed_loop_matrix", "closed_loop_radius",
           "check_stabilizing", "ADMISSIBLE_RTOL"]

# A learned kernel counts as indefinite when its smallest eigenvalue is below -ADMISSIBLE_RTOL
# times its largest: far below what float64 least squares leaves on H* here (about 1e-12
# relative) and far above it for the kernel of a destabilizing policy (order one).
ADMISSIBLE_RTOL = 1e-6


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
        what = "K0 = 0 (the default), so the plant runs open loop and is itself unstable" if zero \
            else "this gain does not stabilize the plant"
        raise PlantError(
            f"{key}: policy_iteration needs a stabilizing initial gain, but u = -K0 zp gives a "
            f"closed-loop spectral radius of {float(radius[b]):.4f} >= 1 in episode {b} "
            f"({len(bad)} of {problem.batch} episode(s)): {what}. Give a stabilizing "
            f"{key}, or use learner.method: value_iteration, which needs none")


class PolicyIterationLearner(MultistepQLearner):
    """Algorithm 1 (policy iteration on the Q-kernel), one-step data, batched over episodes.

    Same protocol as :class:`MultistepQLearner` (``step``, ``done``, ``H``, ``K``, ``status``,
    ``state_dict``...); ``learner.beta`` is ignored (every row is one step). Episodes whose
    evaluated kernel is indefinite are frozen with their previous H and K and reported
    ``not_admissible``.
    """

    name = "policy_iteration"

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.inadmissible = torch.zeros_like(self.converged)

    @property
    def active(self) -> torch.Tensor:
        return super().active & ~self.inadmissible

    def horizon(self) -> int:
        return 1

    def targets(self, data: Transitions) -> tuple[torch.Tensor, torch.Tensor]:
        """``Phi = zbar[k] - gamma zbar[k+1] (batch, rows, f)`` and ``Y = U[k] (batch, rows)``."""
        u_next = -batched_matvec(self.K, data.zp_end)
        z_next = torch.cat([data.zp_end, u_next], -1)
        Phi = quadratic_features(data.z) - data.discount.reshape(-1, 1, 1) * quadratic_features(z_next)
        return Phi, data.cost

    def learn(self, data: Transitions, N_j: int) -> IterationInfo:
        before = (self.H.clone(), self.K.clone(), self.converged.clone())
        active = self.active.clone()
        info = super().learn(data, N_j)
        eig = torch.linalg.eigvalsh(self.H)                          # ascending, (batch, l)
        bad = active & (eig[:, 0] < -ADMISSIBLE_RTOL * eig[:, -1].abs())
        if bad.any():
            keep = bad.reshape(-1, 1, 1)
            self.H = torch.where(keep, before[0], self.H)
            self.K = torch.where(keep, before[1], self.K)
            self.converged = torch.where(bad, before[2], self.converged)
            self.inadmissible |= bad
        return info

    def status(self) -> list[str]:
        out = super().status()
        return [Status.NOT_ADMISSIBLE if bool(self.inadmissible[b]) else s for b, s in enumerate(out)]

    def status_details(self) -> list[dict]:
        out = super().status_details()
        for b, d in enumerate(out):
            if bool(self.inadmissible[b]):
                d["status"] = Status.NOT_ADMISSIBLE
                d["message"] = message(Status.NOT_ADMISSIBLE, detail="H and K are those before it",
                                       advice="Give a stabilizing learner.initial_gain")
        return out

    def state_dict(self) -> dict:
        return {**super().state_dict(), "inadmissible": self.inadmissible}

    def load_state_dict(self, sd: dict) -> None:
        super().load_state_dict(sd)
        self.inadmissible = sd.get("inadmissible", torch.zeros_like(self.converged))
