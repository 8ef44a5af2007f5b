"""Multistep Q-learning value iteration (eq. 28-33), batched over episodes.

Iteration j, for every episode at once:

    z[k]' H^(j+1) z[k] = sum_{i<N_j} gamma^i U[k+i] + gamma^N_j z'[k+N_j] H^j z[k+N_j]   (eq. 28)
    K^(j+1) = (H^(j+1)_uu)^-1 H^(j+1)_u,zp                                           (eq. 29)
    N_j = 1 + floor(beta sqrt(j))                                                     (eq. 30)

where the last block of ``z[k+N_j]`` is the greedy action ``-K^j zp[k+N_j]``. Each episode stops
when ``max|H^(j+1) - H^j| <= tol max|H^(j+1)|``; its H and K are frozen from then on while the
others go on. beta = 0 is one-step value iteration. No model enters: only u, y, w.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .features import greedy_gain, num_features, quadratic_features, quadratic_form, theta_to_kernel
from .identifiability import minimum_norm, z_labels
from .lstsq import LstsqResult, solve_bellman_lstsq
from ..system.plant import batched_matvec
from ..system.problem import TrackingProblem
from .probing import Probing
from .rollouts import Transitions, collect, default_segment, warm_up
from .status import EpisodeMonitor

from .base import IterationInfo, IterativeLearner, step_size

__all__ = ["LearnerSettings", "MultistepQLearner"]


@dataclass
class LearnerSettings:
    """Settings of the iterative learners (see the README's config reference)."""

    beta: float = 4.0
    samples: int = 30
    max_iterations: int = 50
    tol: float = 1e-10
    schedule: str = "window_start"
    rank_rtol: float = 1e-10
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


class MultistepQLearner(IterativeLearner):
    """Value iteration on the Q-kernel from input/output data. Holds its whole state, so a run
    can be stepped, inspected, saved (:meth:`state_dict`) and resumed."""

    name = "value_iteration"

    def __init__(self, problem: TrackingProblem, settings: LearnerSettings, probing: Probing,
                 H0: torch.Tensor | None = None, K0: torch.Tensor | None = None):
        self.problem, self.settings, self.probing = problem, settings, probing
        batch, l, m = problem.batch, problem.nz, problem.plant.ninputs
        like = dict(dtype=problem.x0.dtype, device=problem.x0.device)
        self.H = torch.zeros(batch, l, l, **like) if H0 is None else H0.to(**like).expand(batch, l, l).clone()
        self.K = torch.zeros(batch, m, l - m, **like) if K0 is None else K0.to(**like).expand(batch, m, l - m).clone()
        self.iteration = 0
        self.converged = torch.zeros(batch, dtype=torch.bool, device=like["device"])
        self.failed = torch.zeros(batch, dtype=torch.bool, device=like["device"])   # non-finite data
        self.iterations = torch.zeros(batch, dtype=torch.long)
        self.transitions = torch.zeros(batch, dtype=torch.long)
        self.last = None                                                         # IterationInfo
        self.state, self.k = warm_up(problem, problem.initial_state(), 0, probing)
        self.transitions += problem.window
        self.null = None                                # NullSpace of the last solve, if any
        r = problem.recon
        self.monitor = EpisodeMonitor(batch, num_features(l), problem.zp(self.state).abs().flatten(1).amax(-1),
                                      settings.divergence_limit,
                                      z_labels(r.ninputs, r.noutputs, r.nexo, r.window))

    # -- one iteration ------------------------------------------------------------------------
    def horizon(self) -> int:
        return step_size(self.settings.beta, self.iteration)

    def segment(self) -> int | None:
        """Rows per behaviour trajectory (None: all rows from one)."""
        st = self.settings
        if st.schedule != "window_start" or not st.restart or st.segment == 0:
            return None
        return st.segment if st.segment is not None else default_segment(self.problem)

    def targets(self, data: Transitions) -> tuple[torch.Tensor, torch.Tensor]:
        """``Phi (batch, rows, f)`` and ``Y (batch, rows)`` of eq. 31-33."""
        u_end = -batched_matvec(self.K, data.zp_end)
        z_end = torch.cat([data.zp_end, u_end], -1)
        Y = data.cost + data.discount.unsqueeze(-1) * quadratic_form(self.H, z_end)
        return quadratic_features(data.z), Y

    def solve(self, data: Transitions) -> tuple[torch.Tensor, LstsqResult]:
        """The new kernel ``(batch, l, l)`` from one batched least squares."""
        Phi, Y = self.targets(data)
        # What counts as lost rank is not solved for either (gelsd cut-off), and the directions
        # the data cannot determine are removed (minimum norm), so H does not drift along them.
        res = solve_bellman_lstsq(Phi, Y, rank_rtol=self.settings.rank_rtol,
                                  rcond=self.settings.rank_rtol if Phi.device.type == "cpu" else None)
        res, self.null = minimum_norm(Phi, res, self.problem.plant.ninputs, self.settings.rank_rtol)
        return theta_to_kernel(res.theta, self.problem.nz), res

    def step(self) -> IterationInfo:
        """Collect data under the current gain, solve, update the still-active episodes."""
        N_j = self.horizon()
        active = self.active.clone()
        if self.settings.restart and self.settings.schedule == "window_start" and self.iteration > 0:
            self.restart_behaviour()
        data, self.state, self.k = collect(self.settings.schedule, self.problem, self.state, self.k,
                                           self.K, self.probing, self.settings.samples, N_j,
                                           lead=self.settings.lead, segment=self.segment())
        self.transitions += active.cpu().long() * data.steps
        grown = self.monitor.grown(data.z, active)     # behaviour beyond the divergence bound
        H_new, res = self.solve(data)
        K_new = greedy_gain(H_new, self.problem.plant.ninputs)
        finite_H = torch.isfinite(H_new).flatten(1).all(-1)
        finite_K = torch.isfinite(K_new).flatten(1).all(-1)
        finite = res.finite & finite_H & finite_K & ~grown
        dH = (H_new - self.H).abs().flatten(1).amax(-1)
        dH = torch.where(finite, dH, torch.full_like(dH, float("nan")))
        update = active & finite
        self.H = torch.where(update.reshape(-1, 1, 1), H_new, self.H)
        self.K = torch.where(update.reshape(-1, 1, 1), K_new, self.K)
        scale = H_new.abs().flatten(1).amax(-1)
        self.converged |= update & (dH <= self.settings.tol * scale)
        self.failed |= active & ~finite
        self.monitor.record(self.iteration + 1, active, res, self.null, dH, scale, grown,
                            res.finite, finite_H, finite_K)
        self.iterations += active.cpu().long()
        self.iteration += 1
        self.last = IterationInfo(self.iteration, N_j, dH, res.rank, res.cond, active)
        return self.last

    # -- status -------------------------------------------------------------------------------
    def status(self) -> list[str]:
        """Per episode: ok, not_converged, rank_deficient, ill_conditioned, diverged or
        non_finite (see :mod:`torch_msql.status`)."""
        return self.monitor.status(self.converged, self.settings.cond_limit)

    def status_details(self) -> list[dict]:
        """Per episode: the status, a one-line message and the numbers behind it (rank,
        condition number, last dH, signal growth, undetermined directions)."""
        st = self.settings
        details = self.monitor.details(self.converged, tol=st.tol, cond_limit=st.cond_limit,
                                       max_iterations=st.max_iterations)
        if st.schedule == "every_step" and st.beta > 0:
            for d in details:
                if d["status"] == "not_converged":
                    d["message"] += ("; under the every_step schedule the multistep target is "
                                     "biased (probing inside the windows), so dH need not reach "
                                     "tol: use window_start or bursts")
        return details

    # -- persistence --------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"H": self.H, **self.progress_state(), **self.behaviour_state(),
                "monitor": self.monitor.state_dict()}

    def load_state_dict(self, sd: dict) -> None:
        self.H = sd["H"]
        self.load_progress(sd)
        self.load_behaviour(sd)
        if "monitor" in sd:
            self.monitor.load_state_dict(sd["monitor"])
