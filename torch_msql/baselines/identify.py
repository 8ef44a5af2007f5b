"""Identify-then-design (certainty equivalence): what a control engineer would try first.

From the same one-step rows the Q-learners get, fit an ARX model of the plant by least squares,

    y[k] = Theta [ubar[k]; ybar[k]],      ubar = [u[k-1]; ...; u[k-N]],  ybar = [y[k-1]; ...; y[k-N]]

which is exact for a linear plant when N is at least its observability index (x[k] is a linear
function of the window, Lemma 1). The window zp = [ubar; ybar; w[k-N]] is then the state of a
(non-minimal) model: the input and output registers shift, the newest output is Theta times the
registers, and w[k-N] runs through the reference generator F. The tracking error is
``e[k] = Theta [ubar; ybar] - Cr F^N w[k-N]``. The same discounted ARE as the ground truth
(:func:`torch_msql.riccati.solve_discounted_are`) on this model gives P, and eq. 17 with the
model's matrices gives H over z = [zp; u] and K = Huu^-1 Hu,zp: the same objects the Q-learners
learn, comparable entry by entry with H*.

Only the plant is identified. The reference generator (F, Cr) is the designer's own (the
learners use its state w too, SPEC section 3); Q, R and gamma are the designer's choice.
Every iteration adds ``learner.samples`` new rows to all rows so far and re-identifies; an
episode converges when two consecutive designs agree to ``tol`` (exact data: at iteration 2).
"""

from __future__ import annotations

import torch

from ..errors import RiccatiError
from ..learning.lstsq import LstsqResult, solve_bellman_lstsq
from ..learning.probing import Probing
from ..learning.rollouts import Transitions
from ..learning.rules import UpdateRule
from ..learning.status import Status, any_flag, message
from ..learning.value_iteration import LearnerSettings, MultistepQLearner
from ..system.problem import TrackingProblem
from ..system.riccati import solve_discounted_are

__all__ = ["Identify", "IdentifyLearner", "arx_data", "window_model", "certainty_equivalent_kernel"]


def arx_data(problem: TrackingProblem, data: Transitions) -> tuple[torch.Tensor, torch.Tensor]:
    """Regressors ``[ubar[k]; ybar[k]] (batch, rows, N(m+p))`` and outputs ``y[k] (batch, rows, p)``.

    ``y[k]`` is the newest output in the next window ``zp[k+1]`` (needs one-step rows).
    """
    N, m, p = problem.window, problem.plant.ninputs, problem.plant.noutputs
    d = N * (m + p)
    return data.z[..., :d], data.zp_end[..., N * m:N * m + p]


def window_model(Theta: torch.Tensor, F: torch.Tensor, Cr: torch.Tensor, window: int, ninputs: int):
    """The model with state zp: ``zp[k+1] = Az zp[k] + Bz u[k]``, ``e[k] = Ce zp[k]``.

    ``Theta (batch, p, N(m+p))``, ``F (batch, q, q)``, ``Cr (batch, p, q)``. Returns
    ``Az (batch, nzp, nzp)``, ``Bz (batch, nzp, m)``, ``Ce (batch, p, nzp)``.
    """
    batch, p, _ = Theta.shape
    N, m, q = window, ninputs, F.shape[-1]
    nu, ny = N * m, N * p
    nzp = nu + ny + q
    like = dict(dtype=Theta.dtype, device=Theta.device)
    Az = torch.zeros(batch, nzp, nzp, **like)
    Bz = torch.zeros(batch, nzp, m, **like)
    Bz[:, :m] = torch.eye(m, **like)                                   # u[k] enters ubar
    Az[:, m:nu, :nu - m] = torch.eye(nu - m, **like)                   # ubar shifts
    Az[:, nu:nu + p, :nu + ny] = Theta                                 # y[k] enters ybar
    Az[:, nu + p:nu + ny, nu:nu + ny - p] = torch.eye(ny - p, **like)  # ybar shifts
    Az[:, nu + ny:, nu + ny:] = F                                      # w[k-N] runs on
    Ce = torch.cat([Theta, -Cr @ torch.linalg.matrix_power(F, N)], -1)
    return Az, Bz, Ce


def certainty_equivalent_kernel(problem: TrackingProblem, Theta: torch.Tensor):
    """H ``(batch, l, l)`` of the identified model by the discounted ARE and eq. 17, and
    ``ok (batch,)``: False where the ARE has no stabilizing solution for that model (H is NaN)."""
    exo = problem.exo
    Az, Bz, Ce = window_model(Theta, exo.F, exo.Cr, problem.window, problem.plant.ninputs)
    Pi = Ce.transpose(-1, -2) @ problem.Q @ Ce
    R, gamma = problem.R, problem.gamma
    batch, l = Theta.shape[0], problem.nz
    P = torch.full((batch, l - R.shape[-1], l - R.shape[-1]), float("nan"), dtype=Theta.dtype,
                   device=Theta.device)
    ok = torch.zeros(batch, dtype=torch.bool, device=Theta.device)
    for b in range(batch):         # scipy solves one episode at a time; a bad model fails alone
        s = slice(b, b + 1)
        try:
            P[s], _ = solve_discounted_are(Az[s], Bz[s], Pi[s], R[s], gamma[s])
            ok[b] = True
        except RiccatiError:
            pass
    g = gamma.reshape(-1, 1, 1)
    AzT, BzT = Az.transpose(-1, -2), Bz.transpose(-1, -2)
    H = torch.cat([torch.cat([Pi + g * AzT @ P @ Az, g * AzT @ P @ Bz], -1),
                   torch.cat([g * BzT @ P @ Az, R + g * BzT @ P @ Bz], -1)], -2)
    return 0.5 * (H + H.transpose(-1, -2)), ok


class Identify(UpdateRule):
    """ARX identification + certainty-equivalent LQT design, as a rule of the driver (so it keeps
    the learners' protocol, safety and monitor). ``IterationInfo.rank`` and ``cond`` are those of
    the ARX regression (full rank: N(m+p)).

    Attributes
    ----------
    regressors : torch.Tensor or None
        ``(batch, rows, N(m+p))``: all rows so far.
    outputs : torch.Tensor or None
        ``(batch, rows, p)``.
    Theta : torch.Tensor or None
        ``(batch, p, N(m+p))``: the last identified model.
    arx_full : torch.Tensor or None
        ``(batch,)`` bool: the ARX regression had full rank.
    """

    name = "identify"
    plain = False

    def __init__(self):
        self.regressors = self.outputs = self.Theta = self.arx_full = None

    def horizon(self, learner) -> int:
        """One step per row."""
        return 1

    def solve(self, learner, data: Transitions) -> tuple[torch.Tensor, LstsqResult]:
        """Identify the ARX model from all rows so far (this iteration's added), then the
        certainty-equivalent kernel ``(batch, l, l)``; the diagnostics are the ARX regression's
        ``theta (batch, p N(m+p))``, ``rank (batch,)``, ``cond (batch,)`` and ``finite (batch,)``
        (False also where the design failed)."""
        problem = learner.problem
        X, Y = arx_data(problem, data)
        if self.regressors is not None:
            X, Y = torch.cat([self.regressors, X], 1), torch.cat([self.outputs, Y], 1)
        self.regressors, self.outputs = X, Y
        batch, rows, d = X.shape
        p = Y.shape[-1]
        # One scalar least squares per (episode, output): fold the outputs into the batch.
        Xf = X.unsqueeze(1).expand(batch, p, rows, d).reshape(batch * p, rows, d)
        Yf = Y.transpose(1, 2).reshape(batch * p, rows)
        res = solve_bellman_lstsq(Xf, Yf, rank_rtol=learner.settings.rank_rtol)
        self.Theta = res.theta.reshape(batch, p, d)
        full = (res.rank.reshape(batch, p) == d).all(-1)
        finite = res.finite.reshape(batch, p).all(-1)
        H, ok = certainty_equivalent_kernel(problem, torch.where(
            finite.reshape(-1, 1, 1), self.Theta, torch.zeros_like(self.Theta)))
        learner.null = None
        self.arx_full = full
        summary = LstsqResult(theta=self.Theta.flatten(1), rank=res.rank.reshape(batch, p).amin(-1),
                              cond=res.cond.reshape(batch, p).amax(-1), finite=finite & ok)
        return H, summary

    def status_flags(self, learner, flags: dict) -> dict:
        """``rank_deficient`` where the ARX regression lost rank (the inputs were not exciting
        enough to identify the plant) and the episode is not ok otherwise."""
        if self.arx_full is None:
            return {}
        batch = self.arx_full.shape[0]
        return {Status.RANK_DEFICIENT: ~self.arx_full.cpu() & any_flag(batch, flags)}

    def describe(self, learner, details: list[dict]) -> None:
        """The message of an episode whose ARX regression lost rank: that rank against the
        regressors' N(m+p) (the monitor's would count H's directions)."""
        if self.arx_full is None:
            return
        d_arx = self.regressors.shape[-1]
        for b, d in enumerate(details):
            if d["status"] == Status.RANK_DEFICIENT and not bool(self.arx_full[b]):
                d["message"] = message(
                    Status.RANK_DEFICIENT, iteration=d.get("iteration", learner.iteration),
                    detail=f"the ARX regression of the plant has rank {d['rank']} of its {d_arx} regressors "
                           "(the window's past inputs and outputs)",
                    advice="Excite the plant (raise learner.exploration.scale, or a signal other than none)")

    def state_dict(self) -> dict:
        return {"regressors": self.regressors, "outputs": self.outputs, "arx_full": self.arx_full}

    def load_state_dict(self, sd: dict) -> None:
        self.regressors, self.outputs = sd.get("regressors"), sd.get("outputs")
        self.arx_full = sd.get("arx_full")


def IdentifyLearner(problem: TrackingProblem, settings: LearnerSettings, probing: Probing | None,
                    *args, **kwargs) -> MultistepQLearner:
    """The driver with the :class:`Identify` rule: identify-then-design with the learners'
    protocol.

    Parameters
    ----------
    problem, settings, probing
        As :class:`~torch_msql.learning.value_iteration.MultistepQLearner`'s (its docstring gives
        their types and shapes).
    *args, **kwargs
        Its ``H0``, ``K0``, ``signal_scale`` (by position too) and ``guard_bound``.

    Returns
    -------
    MultistepQLearner
        ``rule`` a fresh :class:`Identify`.

    Raises
    ------
    ConfigError
        As :class:`~torch_msql.learning.value_iteration.MultistepQLearner`.
    """
    return MultistepQLearner(problem, settings, probing, *args, rule=Identify(), **kwargs)
