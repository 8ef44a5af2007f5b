"""Differentiable-simulation baseline (``learner.method: bptt``): gradient descent on the gain.

The output-feedback policy ``u = -K zp`` is rolled out through the torch plant from a batch of
excited, consistent initial windows (:func:`.policy_cost.excited_windows`), and ``K`` follows
the gradient of the discounted cost of those rollouts, obtained by autograd through time
(:func:`.evaluation.discounted_cost`). This learner *knows the model* (it simulates the plant
at will, from states of its choosing), so it is an upper reference, not a competitor on data:
``transitions`` counts the plant steps it simulated, and :attr:`BPTTLearner.evaluations` the
rollouts (forward and backward passes) it needed.

The loss of episode b is ``(J_b(K) - c_b) / (J_b(K^0) - c_b)``, where ``c_b`` is the cost of the
first step's tracking error, which no gain can change (y[k] does not depend on u[k]);
subtracting it keeps the controllable part visible in float64. Optimizers: ``lbfgs`` (strong
Wolfe line search; its curvature pairs couple the episodes) or ``adam`` (elementwise, so the
episodes are independent). An episode converges when one optimizer step changes K by at most
``tol max|K|``; its K is frozen from then on. There is no Q-kernel: ``H`` is NaN (written as
null in result.json), and so is ``IterationInfo.dH``; ``rank``/``cond`` describe the initial
windows ``(windows, nzp)`` (full rank nzp is needed for K* to be the unique minimizer).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..system.evaluation import discounted_cost
from ..threads import default_threads
from ..learning.base import IterationInfo, IterativeLearner, max_abs, max_abs_error
from ..system.evaluation import cost_horizon, excited_windows
from ..system.problem import LoopState, TrackingProblem
from ..system.reconstruction import Window
from ..learning.lstsq import rank_cutoff
from ..learning.status import Status, message

__all__ = ["BPTTSettings", "BPTTLearner", "OPTIMIZERS"]

OPTIMIZERS = ("lbfgs", "adam")
DEFAULT_LR = {"lbfgs": 1.0, "adam": 0.01}


@dataclass
class BPTTSettings:
    """Settings of :class:`BPTTLearner` (the config's ``learner.bptt`` section).

    Attributes
    ----------
    optimizer : str
        ``lbfgs`` or ``adam``.
    lr : float or None
        The learning rate; None for 1.0 (lbfgs) or 0.01 (adam).
    horizon : int
        The rollout length; 0 for the T with gamma^T <= 1e-12.
    windows : int
        Initial windows per episode.
    state_scale : float
        The initial states' spread relative to the reference amplitude.
    input_scale : float
        The initial windows' inputs' spread relative to the reference amplitude.
    evaluations_per_step : int
        lbfgs's ``max_iter``: rollouts per optimizer step at most.
    tol : float
        Relative K change that counts as converged.
    max_iterations : int
        Optimizer steps at most.
    seed : int
        Of the initial windows.
    rank_rtol : float or None
        Override of the rank cut-off of the initial windows (None: what the dtype resolves).
    """

    optimizer: str = "lbfgs"
    lr: float | None = None
    horizon: int = 0
    windows: int = 64
    state_scale: float = 1.0
    input_scale: float = 1.0
    evaluations_per_step: int = 20
    tol: float = 1e-9
    max_iterations: int = 50
    seed: int = 0
    rank_rtol: float | None = None


class BPTTLearner(IterativeLearner):
    """Gradient descent on ``K (batch, m, nzp)`` through the simulator.

    The learner protocol of :class:`~torch_msql.learning.value_iteration.MultistepQLearner`
    (step, done, H, K, converged, failed, iterations, transitions, status, state_dict). It knows
    the model: an upper reference, not a competitor on data. ``H (batch, l, l)`` is NaN (there
    is no Q-kernel).

    Parameters
    ----------
    problem : TrackingProblem
        The plant (with a model), reference, weights, discount and window, ``batch`` episodes.
    settings : BPTTSettings
        The optimizer and its rollouts.
    K0 : torch.Tensor, optional
        ``(batch, m, nzp)`` or ``(m, nzp)``: the initial gain (zeros when omitted).

    Raises
    ------
    ValueError
        ``settings.optimizer`` is not lbfgs or adam.
    """

    name = "bptt"
    has_kernel = False                         # H and dH are NaN: see the module docstring
    schedule_tag = "schedule/bptt_horizon"     # IterationInfo.N_j holds the rollout horizon

    def __init__(self, problem: TrackingProblem, settings: BPTTSettings, K0: torch.Tensor | None = None):
        if settings.optimizer not in OPTIMIZERS:
            raise ValueError(f"unknown optimizer {settings.optimizer!r}; choose one of {OPTIMIZERS}")
        self.problem, self.settings = problem, settings
        default_threads()           # the command line's 1 thread, unless chosen (torch_msql.threads)
        batch, l, m = problem.batch, problem.nz, problem.plant.ninputs
        like = dict(dtype=problem.x0.dtype, device=problem.x0.device)
        K = torch.zeros(batch, m, l - m, **like) if K0 is None else K0.to(**like).expand(batch, m, l - m).clone()
        self.param = K.clone().requires_grad_(True)
        self.K = K.clone()
        self.H = torch.full((batch, l, l), float("nan"), **like)
        self.horizon = settings.horizon or cost_horizon(problem.gamma)
        self.windows = excited_windows(problem, settings.windows, seed=settings.seed,
                                       state_scale=settings.state_scale, input_scale=settings.input_scale)
        zp0 = problem.zp(self.windows)                                        # (batch, S, nzp)
        s = torch.linalg.svdvals(zp0)
        self.window_rank = (s > rank_cutoff(s, zp0.shape[-2], zp0.shape[-1], settings.rank_rtol)).sum(-1).cpu()
        self.window_cond = s[..., 0] / s[..., -1].clamp_min(torch.finfo(s.dtype).tiny)
        with torch.no_grad():       # the part of J no gain changes: the first step's tracking error
            zero = torch.zeros(batch, settings.windows, m, **like)
            self.fixed = problem.step(self.windows, zero)[1].sum(-1)           # (batch,)
            self.scale = (discounted_cost(problem, K, self.horizon, self.windows) - self.fixed) \
                .clamp_min(torch.finfo(K.dtype).tiny)
        lr = settings.lr if settings.lr is not None else DEFAULT_LR[settings.optimizer]
        if settings.optimizer == "lbfgs":
            self.optimizer = torch.optim.LBFGS([self.param], lr=lr, max_iter=settings.evaluations_per_step,
                                               history_size=20, line_search_fn="strong_wolfe",
                                               tolerance_grad=1e-14, tolerance_change=1e-16)
        else:
            self.optimizer = torch.optim.Adam([self.param], lr=lr)
        self.iteration = 0
        self.evaluations = 0                                                  # forward + backward passes
        self.converged = torch.zeros(batch, dtype=torch.bool, device=like["device"])
        self.failed = torch.zeros(batch, dtype=torch.bool, device=like["device"])
        self.iterations = torch.zeros(batch, dtype=torch.long)
        self.transitions = torch.full((batch,), settings.windows * problem.window, dtype=torch.long)
        self.loss = torch.full((batch,), float("nan"), **like)                   # last normalized J - c
        self.dK = None                                                        # (batch,) last step
        self.last = None

    # -- protocol -----------------------------------------------------------------------------
    def objective(self, K: torch.Tensor) -> torch.Tensor:
        """Normalized controllable cost per episode, differentiable in ``K``.

        Parameters
        ----------
        K : torch.Tensor
            ``(batch, m, nzp)``: the gains.

        Returns
        -------
        torch.Tensor
            ``(batch,)``: ``(J(K) - c) / (J(K^0) - c)`` over the initial windows.
        """
        J = discounted_cost(self.problem, K, self.horizon, self.windows)
        return (J - self.fixed) / self.scale

    def _closure(self, mask: torch.Tensor):
        def closure():
            self.optimizer.zero_grad()
            per_episode = self.objective(self.param)
            ok = mask & torch.isfinite(per_episode)
            loss = torch.where(ok, per_episode, torch.zeros_like(per_episode)).sum()
            loss.backward()
            # episodes that are done or diverged must not steer the (coupled) lbfgs step
            self.param.grad = torch.where(ok.reshape(-1, 1, 1), self.param.grad.nan_to_num(),
                                          torch.zeros_like(self.param.grad))
            self.loss = per_episode.detach()
            self.evaluations += 1
            self._evals_this_step += 1
            return loss
        return closure

    def step(self) -> IterationInfo:
        """One optimizer step (lbfgs: up to ``evaluations_per_step`` rollouts).

        Returns
        -------
        IterationInfo
            ``N_j`` the rollout horizon; per episode ``(batch,)``: ``dH`` NaN, ``rank`` and
            ``cond`` of the initial windows, ``active``.
        """
        active = self.active.clone()
        before = self.param.detach().clone()
        self._evals_this_step = 0
        self.optimizer.step(self._closure(active))
        steps = self._evals_this_step * self.settings.windows * self.horizon
        self.transitions += active.cpu().long() * steps
        K_new = self.param.detach()
        finite = torch.isfinite(K_new).flatten(1).all(-1) & torch.isfinite(self.loss)
        dK = max_abs_error(K_new, before)
        self.dK = dK
        update = active & finite
        self.K = torch.where(update.reshape(-1, 1, 1), K_new, self.K)
        self.converged |= update & (dK <= self.settings.tol * max_abs(K_new))
        self.failed |= active & ~finite
        self.iterations += active.cpu().long()
        self.iteration += 1
        nan = torch.full_like(dK, float("nan"))
        self.last = IterationInfo(self.iteration, self.horizon, nan, self.window_rank, self.window_cond, active)
        return self.last

    def status_details(self, verdict: torch.Tensor | None = None) -> list[dict]:
        """Per episode: the status (:meth:`status`, with ``verdict``), a one-line message and the
        numbers behind it.

        Returns
        -------
        list of dict
            ``batch`` records: ``status``, ``message``, ``iteration``, ``dK``, ``evaluations``.
        """
        out = []
        for b, status in enumerate(self.status(verdict)):
            dK = float(self.dK[b]) if self.dK is not None else math.nan
            j = int(self.iterations[b])
            msg = {Status.OK: dict(detail=f"the last step changed K by {dK:.2e} <= tol max|K|"),
                   Status.NOT_CONVERGED: dict(detail=f"K still changed by {dK:.2e} in the last step (tol "
                                                     f"{self.settings.tol:g})",
                                              advice="raise learner.max_iterations"),
                   Status.RANK_DEFICIENT: dict(detail=f"the initial windows span {int(self.window_rank[b])} < "
                                                      f"{self.problem.nzp} directions, so K* is not the unique "
                                                      "minimizer"),
                   Status.NON_FINITE: dict(detail="the rollout cost or K",
                                           advice="a destabilizing step?")}.get(status, {})
            msg = message(status, **{"iteration": j, "detail": "", "advice": "", **msg})
            out.append({"status": status, "message": msg, "iteration": int(self.iterations[b]), "dK": dK,
                        "evaluations": self.evaluations})
        return out

    def result_extras(self) -> dict:
        """result.json's ``bptt`` entry: what it took (gradient evaluations, plant steps).

        Returns
        -------
        dict
            ``{"bptt": {...}}``.
        """
        return {"bptt": {"optimizer": self.settings.optimizer, "optimizer_steps": self.iteration,
                         "evaluations": self.evaluations, "plant_steps": self.transitions.tolist(),
                         "horizon": self.horizon, "windows": self.settings.windows,
                         "loss": [float(v) for v in self.loss.tolist()]}}

    def status_flags(self) -> dict:
        """What applies to each episode: non_finite, rank_deficient (windows) or not_converged.

        Returns
        -------
        dict
            Status -> ``(batch,)`` bool.
        """
        return {Status.NON_FINITE: self.failed, Status.NOT_CONVERGED: ~self.converged,
                Status.RANK_DEFICIENT: (self.window_rank < self.problem.nzp) & ~self.converged.cpu()}

    # -- persistence --------------------------------------------------------------------------
    def state_dict(self) -> dict:
        w = self.windows
        return {"param": self.param.detach().clone(), **self.progress_state(),
                "evaluations": self.evaluations, "optimizer": self.optimizer.state_dict(), "fixed": self.fixed,
                "scale": self.scale, "dK": self.dK,
                "windows": {"x": w.x, "w": w.w, "window": tuple(w.window)}}

    def load_state_dict(self, sd: dict) -> None:
        with torch.no_grad():
            self.param.copy_(sd["param"])
        self.load_progress(sd)
        self.evaluations = int(sd["evaluations"])
        self.optimizer.load_state_dict(sd["optimizer"])
        self.fixed, self.scale, self.dK = sd["fixed"], sd["scale"], sd["dK"]
        ws = sd["windows"]
        self.windows = LoopState(ws["x"], ws["w"], Window(*ws["window"]))
