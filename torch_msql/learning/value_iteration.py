"""Multistep Q-learning value iteration (eq. 28-33), batched over episodes.

Iteration j, for every episode at once:

    z[k]' H^(j+1) z[k] = sum_{i<N_j} gamma^i U[k+i] + gamma^N_j z'[k+N_j] H^j z[k+N_j]   (eq. 28)
    K^(j+1) = (H^(j+1)_uu)^-1 H^(j+1)_u,zp                                           (eq. 29)
    N_j = 1 + floor(beta sqrt(j))                                                     (eq. 30)

where the last block of ``z[k+N_j]`` is the greedy action ``-K^j zp[k+N_j]``. Each episode stops
when ``max|H^(j+1) - H^j| <= tol max|H^(j+1)|`` on the part of H the data determine (the exact
invariants of :mod:`.identifiability` and lost rank removed from the difference) and K has
settled as far as that tolerance on H implies (:meth:`MultistepQLearner.gain_sensitivity`); its H
and K are frozen from then on while the others go on. The tolerance is never below what the working dtype can reach
(:meth:`MultistepQLearner.tolerance`) nor below what the solve resolves, eps cond of the scaled
features (once H sits at that rounding floor, dH only fluctuates there). beta = 0 is one-step value iteration;
there ``learner.reuse`` keeps the rows of past collections (:mod:`.kept_rows`) and sweeps value
iteration to its fixed point on all of them after each collection.
No model enters the learning: only u, y, w (and the designer's reference generator F, w0, for
its invariants).
"""

from __future__ import annotations

import math
import dataclasses

import torch

from ..errors import ConfigError
from ..threads import default_threads
from .features import check_samples, default_samples, greedy_gain, kernel_to_theta, num_features, theta_to_kernel
from .identifiability import (Invariants, exact_invariants, exosystem_invariants, gain_features, nonzero_columns,
                             project_out, z_labels)
from .instruments import applied_probing, instrumental_system, instruments
from . import active as active_mod
from .active import ActiveSubset, scatter_result
from .kept_rows import KeptRows, check_reuse, reuse_window, sweep_map, target_kernel
from .lstsq import MAX_WEAK, WEAK_RTOL, LstsqResult, solve_bellman_lstsq, weakest_of, with_exact_cond
from ..system.fused import fusable
from ..system.policy_cost import stein
from ..system.problem import TrackingProblem
from .probing import Probing
from .rollouts import Transitions, _segment_lengths, collect, default_segment, warm_up
from .safety import (MAX_BACKTRACKS, SafeGain, growth_reason, hold_limit, loop_growth, loop_growth_reason,
                     loop_radius)
from .monitor import DIVERGED_ADVICE, EpisodeMonitor
from .guard import Guard
from .rules import UpdateRule, ValueIteration
from .status import Status, merge_flags, message

from .base import IterationInfo, IterativeLearner, max_abs
from .settings import LearnerSettings

__all__ = ["LearnerSettings", "MultistepQLearner", "TOL_EPS"]

# The stopping tolerance is at least this many eps of the working dtype: dH of a converged run
# sits at the rounding floor of the solve, a few hundred eps times the conditioning.
TOL_EPS = 1000.0
# learner.reuse: at most this many value-iteration sweeps on the kept rows per collection (one
# step VI contracts at about gamma per sweep: 0.9 needs some 300 from H = 0 to rounding); a run
# whose sweeps stop short goes on from there with the next collection.
MAX_SWEEPS = 1000
# ... and they stop where a sweep changes H by at most this fraction of the stopping tolerance
# (what is left to the fixed point is about gamma / (1 - gamma) times the last change).
SWEEP_TOL = 1e-2
# ... and where they ran away (a target that is not finite), the one sweep from the kernel they
# started from is taken instead (False: the episode fails, as before; for the tests).
RUNAWAY_FALLBACK = True
# Below float64, an iteration whose K is resolved only to worse than this (relative) is not used:
# a gain that far off can destabilize the plant, and float64 resolves the same data.
UNRESOLVED = 0.1


class MultistepQLearner(IterativeLearner):
    """The iteration driver of the Q-kernel learners, batched over episodes; by default value
    iteration from input/output data (eq. 28-33).

    One iteration, the same for every rule: collect rows under the current gain, solve them
    (``rule.solve``), adopt or hold the update (``rule.judge``, the safety of :mod:`.safety`),
    apply the stopping rule, record it in the monitor; the guard of one physical trajectory
    (``guard_bound``, :mod:`.guard`) watches the plant while it runs. Policy iteration, the hybrid
    and identify-then-design are other rules (:mod:`.rules`): :func:`~.policy_iteration.PolicyIterationLearner`
    and the like build this class with theirs. The final status is decided here, once
    (:meth:`status`). Holds its whole state, so a run can be stepped, inspected, saved
    (:meth:`state_dict`) and resumed. ``l = nzp + m`` is the length of ``z = [zp; u]``.

    Parameters
    ----------
    problem : TrackingProblem
        The plant, reference, weights, discount and window, ``batch`` episodes.
    settings : LearnerSettings
        The learner's settings; ``samples=None`` is filled in with the default.
    probing : Probing or None
        The probing signal ``(batch, m)`` per step, in the problem's dtype; None for rows read
        from a recorded log (:mod:`torch_msql.run.fit`): nothing to simulate.
    H0 : torch.Tensor, optional
        ``(batch, l, l)`` or ``(l, l)``: the initial kernel H^0 (zeros when omitted).
    K0 : torch.Tensor, optional
        ``(batch, m, nzp)`` or ``(m, nzp)``: the initial gain K^0 (zeros when omitted).
    signal_scale : torch.Tensor, optional
        ``(batch,)``: the signals' size the divergence test measures against (default the
        problem's ``signal_scale``, else max|zp| after the warm-up).
    rule : UpdateRule, optional
        What one iteration solves and adopts (default :class:`.rules.ValueIteration`); one
        instance per learner (it holds per-episode state).
    guard_bound : torch.Tensor, optional
        ``(batch,)`` or a scalar: run under the guard of one physical trajectory
        (:class:`.guard.Guard`, the ``bursts`` schedule) with this bound on ``max|y|``.

    Attributes
    ----------
    rule : UpdateRule
        The update rule.
    guard : Guard or None
        The guard, where ``guard_bound`` was given.
    H : torch.Tensor
        ``(batch, l, l)``: the current kernel.
    K : torch.Tensor
        ``(batch, m, nzp)``: the current gain, ``u = -K zp``.
    iteration : int
        Iterations run.
    converged : torch.Tensor
        ``(batch,)`` bool: the episodes that met the stopping rule (frozen from then on).
    failed : torch.Tensor
        ``(batch,)`` bool: the episodes stopped by non-finite data or a solution that is not.
    iterations : torch.Tensor
        ``(batch,)`` long: the iterations each episode was active.
    transitions : torch.Tensor
        ``(batch,)`` long: the plant steps each episode used while active.
    last : IterationInfo or None
        What the last :meth:`step` did.

    Raises
    ------
    ConfigError
        ``settings.samples`` too few for the unknowns of H, ``settings.reuse`` not possible with
        these settings, or a probing of another dtype than the problem's.
    """

    def __init__(self, problem: TrackingProblem, settings: LearnerSettings, probing: Probing | None,
                 H0: torch.Tensor | None = None, K0: torch.Tensor | None = None,
                 signal_scale: torch.Tensor | None = None, rule: UpdateRule | None = None,
                 guard_bound: torch.Tensor | None = None):
        self.rule = rule if rule is not None else ValueIteration()
        if settings.samples is None:
            settings = dataclasses.replace(settings, samples=default_samples(problem.nz))
        self.problem, self.settings, self.probing = problem, settings, probing
        batch, l, m = problem.batch, problem.nz, problem.plant.ninputs
        like = dict(dtype=problem.x0.dtype, device=problem.x0.device)
        default_threads()           # the command line's 1 thread, unless chosen (torch_msql.threads)
        if probing is not None:     # a recorded log's rows are what they are (torch_msql.run.fit)
            check_samples(settings.samples, l)
            if probing.dtype != like["dtype"]:
                raise ConfigError(f"probing: dtype {probing.dtype} differs from the problem's {like['dtype']}; "
                                  "build it with Probing(..., dtype=problem.x0.dtype)")
        self.H = torch.zeros(batch, l, l, **like) if H0 is None else H0.to(**like).expand(batch, l, l).clone()
        self.K = torch.zeros(batch, m, l - m, **like) if K0 is None else K0.to(**like).expand(batch, m, l - m).clone()
        self.iteration = 0
        self.converged = torch.zeros(batch, dtype=torch.bool, device=like["device"])
        self.failed = torch.zeros(batch, dtype=torch.bool, device=like["device"])   # non-finite data
        self.iterations = torch.zeros(batch, dtype=torch.long)
        self.transitions = torch.zeros(batch, dtype=torch.long)
        self.last = None                                                         # IterationInfo
        if probing is None:     # rows from a recorded log (torch_msql.run.fit): nothing to simulate
            self.state, self.k = None, 0
        else:
            self.state, self.k = warm_up(problem, problem.initial_state(), 0, probing)
            self.transitions += problem.window
        self.null = None                                # NullSpace of the last solve, if any
        self.invariants = None                          # Invariants of the last solve
        r = problem.recon
        self.exo_invariants = exosystem_invariants(problem.exo.F, problem.exo.w0, l,
                                                   r.window * (r.ninputs + r.noutputs))
        if signal_scale is None:        # a problem may say what its signals' size is (the servo one)
            signal_scale = getattr(problem, "signal_scale", None)
        if signal_scale is None:
            signal_scale = problem.zp(self.state).abs().flatten(1).amax(-1)
        self.monitor = EpisodeMonitor(batch, num_features(l), signal_scale,
                                      settings.divergence_limit,
                                      z_labels(r.ninputs, r.noutputs, r.nexo, r.window), dtype=like["dtype"],
                                      columns=getattr(problem, "growth_columns", None))
        self.safety = SafeGain(self.H, self.K)          # the last safe kernel and gain (.safety)
        self.guard = None if guard_bound is None else Guard(problem, guard_bound, self.K)
        what = self.rule.name + (", guarded" if self.guard is not None else "")
        self.reuse = check_reuse(settings.reuse, settings.beta, self.plain, settings.estimator, what)
        self.kept_rows = None if self.reuse == "none" or probing is None else \
            KeptRows(reuse_window(self.reuse), problem.gamma.to(**like), m)
        self.fixed_rows = None                          # (data, KeptRows[, max|z|]) of a log (fix_rows)
        self.rule.bind(self)

    @property
    def name(self) -> str:
        """The config's ``learner.method`` of the rule."""
        return self.rule.name

    @property
    def plain(self) -> bool:
        """Plain value iteration: its own targets and solve, one collection per step (no guard)."""
        return self.rule.plain and self.guard is None

    @property
    def active(self) -> torch.Tensor:
        """``(batch,)``: episodes still learning (not converged or failed, and not stopped by the
        rule or the guard)."""
        active = super().active
        excluded = self.rule.excluded(self)
        if excluded is not None:
            active = active & ~excluded
        return active if self.guard is None else active & ~self.guard.tripped

    # -- one iteration ------------------------------------------------------------------------
    def horizon(self) -> int:
        """N_j of the next iteration (eq. 30).

        Returns
        -------
        int
            ``1 + floor(beta sqrt(j))`` under value iteration; the rule's (:mod:`.rules`).
        """
        return self.rule.horizon(self)

    def segment(self) -> int | None:
        """Rows per behaviour trajectory (None: all rows from one).

        Returns
        -------
        int or None
            ``settings.segment``, or the automatic one, under window_start with restart; else None.
        """
        st = self.settings
        if st.schedule != "window_start" or not st.restart or st.segment == 0:
            return None
        return st.segment if st.segment is not None else default_segment(self.problem)

    def targets(self, data: Transitions) -> tuple[torch.Tensor, torch.Tensor]:
        """The rule's least-squares system for the current H and K (value iteration: eq. 31-33,
        :func:`.rules.value_iteration_targets`).

        Parameters
        ----------
        data : Transitions
            The rows and the pieces of their targets, batch first.

        Returns
        -------
        Phi : torch.Tensor
            ``(batch, rows, f)``: the features the rule regresses on.
        Y : torch.Tensor
            ``(batch, rows)``: its targets.
        """
        return self.rule.targets(self, data)

    def tolerance(self) -> float:
        """The stopping tolerance: ``tol``, but never below ``TOL_EPS`` times the dtype's eps.

        float32: about 1.2e-4; float64's floor 2.2e-13 is below every sensible tol.

        Returns
        -------
        float
            The relative tolerance on H.
        """
        return max(self.settings.tol, TOL_EPS * torch.finfo(self.H.dtype).eps)

    def solve(self, data: Transitions, invariants: Invariants | None = None,
              targets=None) -> tuple[torch.Tensor, LstsqResult]:
        """The new kernel from one batched least squares.

        Parameters
        ----------
        data : Transitions
            The rows, ``z (batch, rows, l)`` and the pieces of their targets.
        invariants : Invariants, optional
            Those of ``data.z`` if already computed (they depend on the rows' z alone, not the
            targets).
        targets : callable, optional
            ``targets(learner, data) -> (Phi (batch, rows, f), Y (batch, rows))``: the system to
            solve (default the rule's).

        Returns
        -------
        H : torch.Tensor
            ``(batch, l, l)``: the new kernel.
        res : LstsqResult
            The solve's ``theta (batch, f)``, ``rank (batch,)``, ``cond (batch,)``, ``finite (batch,)``, ...
        """
        if self.fixed_rows is not None and data is self.fixed_rows[0]:
            if self.fixed_rows[1] is None:          # factored at the first iteration that uses them
                self.fixed_rows = (data, KeptRows.fixed(data, self.problem.plant.ninputs), *self.fixed_rows[2:])
            return self.solve_kept(self.fixed_rows[1], self.H, self.K)
        Phi, Y = (targets or self.rule.targets)(self, data)
        m = self.problem.plant.ninputs
        if self.settings.estimator == "iv":        # the behaviour's gain K is still self.K here
            r = self.problem.recon
            Phi, Y = instrumental_system(Phi, Y, instruments(data.z, self.K, r.window, m, r.noutputs))
        # Exact invariants are removed (minimum norm) in the same QR solve; lost rank beyond
        # them is not solved for either, so H does not drift along what the data cannot fix.
        self.invariants = invariants if invariants is not None else exact_invariants(data.z, self.exo_invariants, m)
        lazy = self.lazy_weak()
        self._kept = {} if lazy else None
        res = solve_bellman_lstsq(Phi, Y, rank_rtol=self.settings.rank_rtol,
                                  constraints=self.invariants.basis, ninputs=m, weak=not lazy, stash=self._kept,
                                  estimate_cond=self.estimates_cond())
        self.null = res.null
        return theta_to_kernel(res.theta, self.problem.nz), res

    def estimates_cond(self) -> bool:
        """Whether the solve may bound cond from its QR instead of computing singular values
        (:func:`.lstsq.solve_bellman_lstsq`): plain value iteration in float64, whose
        :meth:`learn` finds cond exactly wherever the stopping rule or an episode's last record
        reads it, and a cond_limit no bound below 1/WEAK_RTOL can straddle (ill_conditioned is
        then never in doubt: a bracketed cond is below 1/WEAK_RTOL). Below float64 every
        iteration's cond sets whether K is resolved, so it is computed."""
        return self.plain and self.H.dtype == torch.float64 and self.settings.cond_limit >= 1.0 / WEAK_RTOL

    def fix_rows(self, data: Transitions) -> None:
        """Factor once the one-step rows that every :meth:`learn` call will be given.

        Their features are fixed and only the targets change, so they are factored once
        (:mod:`.kept_rows`) and each iteration costs ``Q'Y`` and a solve of the small triangular
        system instead of a least squares on every row.

        Parameters
        ----------
        data : Transitions
            One-step rows (a recorded log, :mod:`torch_msql.run.fit`), ``z (batch, rows, l)``.
        """
        if self.rule.plain and self.settings.estimator == "lstsq" \
                and int(data.z.shape[1]) > 0 and bool((data.discount == self.problem.gamma).all()):
            self.fixed_rows = (data, None)

    def monitored(self, data: Transitions) -> torch.Tensor:
        """What the monitor reads of ``data`` (its max|z|, NaN as 0): ``data.z``, or for the fixed
        rows of a log their largest magnitudes ``(batch, 1, l)``, found once."""
        if self.fixed_rows is None or data is not self.fixed_rows[0]:
            return data.z
        if len(self.fixed_rows) == 2:
            z = data.z.detach().abs()
            peak = torch.where(torch.isnan(z), torch.zeros_like(z), z).amax(1, keepdim=True)
            self.fixed_rows = (*self.fixed_rows, peak)
        return self.fixed_rows[2]

    def solve_kept(self, kept: KeptRows, H: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, LstsqResult]:
        """:meth:`solve` on every row of ``kept`` for the target of ``H`` and ``K``."""
        m = self.problem.plant.ninputs
        self.invariants = kept.invariants(self.exo_invariants)
        lazy = self.lazy_weak()
        self._kept = {} if lazy else None
        R, QtY = kept.system(H, K)
        res = solve_bellman_lstsq(R, QtY, rank_rtol=self.settings.rank_rtol, constraints=self.invariants.basis,
                                  ninputs=m, weak=not lazy, stash=self._kept, data_rows=kept.rows.rows,
                                  col_max=kept.rows.col_max)
        self.null = res.null
        return theta_to_kernel(res.theta, self.problem.nz), res

    def sweep_kept(self) -> tuple[torch.Tensor, LstsqResult]:
        """Value iteration to its fixed point on the kept rows (``learner.reuse``), from the
        current H and K: every sweep is ``Q'Y`` of the compressed rows and one product with the
        least-squares map of their factor (the minimum-norm solution of the equilibrated system
        with the invariants appended, the cut-off of :func:`.lstsq.rank_cutoff`). The kernel
        returned and its diagnostics are those of an ordinary solve at the last sweep's target."""
        kept, m, l = self.kept_rows, self.problem.plant.ninputs, self.problem.nz
        inv = kept.invariants(self.exo_invariants)
        X, cond = sweep_map(kept, inv.basis, self.settings.rank_rtol)
        tol = torch.clamp(torch.finfo(self.H.dtype).eps * cond, min=self.tolerance())
        # theta = X Q'Y = X c + gamma X P theta_p(G): the products with X once per collection
        f = X.shape[-1]
        R = kept.rows.R
        Xc = (X @ R[..., -1:])[..., 0]
        XP = kept.discount.reshape(-1, 1, 1) * (X @ R[..., f:-1])
        H, K = self.H, self.K
        sweeping = self.active.clone() & torch.isfinite(X).flatten(1).all(-1)
        last = torch.full_like(cond, float("inf"))
        for _ in range(MAX_SWEEPS):
            theta = Xc + (XP @ kernel_to_theta(target_kernel(H, K)).unsqueeze(-1))[..., 0]
            H_new = theta_to_kernel(theta, l)
            change = max_abs(H_new - H)
            good = sweeping & torch.isfinite(change)
            size = max_abs(H_new)
            H = torch.where(good.reshape(-1, 1, 1), H_new, H)
            K = torch.where(good.reshape(-1, 1, 1), greedy_gain(H, m), K)
            # done: settled well inside the tolerance, or within it and no longer shrinking (the
            # rounding floor of the solve)
            settled = (change <= SWEEP_TOL * tol * size) | ((change >= last) & (change <= tol * size))
            sweeping = good & ~settled
            last = change
            if not bool(sweeping.any()):
                break
        H_new, res = self.solve_kept(kept, H, K)
        # Sweeps that ran away (noisy rows of an unstable gain can make the fitted operator
        # expand, measured at noise 1e-3: H to overflow) leave a target that is not finite; those
        # episodes take the one sweep from the kernel they started from instead.
        away = ~res.finite & torch.isfinite(X).flatten(1).all(-1)
        if RUNAWAY_FALLBACK and bool(away.any()):        # the others' kernels as they were: their solve is the same
            back = away.reshape(-1, 1, 1)
            H_new, res = self.solve_kept(kept, torch.where(back, self.H, H), torch.where(back, self.K, K))
        return H_new, res

    def undetermined(self, res: LstsqResult) -> torch.Tensor:
        """``(batch, f, e)``, e <= f: the exact invariants and the lost rank of the last solve
        (columns that are zero in every episode left out: they span nothing)."""
        f = num_features(self.problem.nz)
        inv = self.invariants.basis if self.invariants is not None else \
            torch.zeros(self.problem.batch, f, 0, dtype=self.H.dtype, device=self.H.device)
        if res.null is None:
            return inv
        return torch.cat([inv, nonzero_columns(res.null.basis[..., inv.shape[-1]:])], -1)

    def weak_limit(self, res: LstsqResult, H: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        """``(batch,)`` relative K error that rounding along the weak directions may leave: a
        change of theta along each of them by the typical rounding error there, ``eps / s``
        times the size of theta (the worst-case bound adds a factor max(rows, f))."""
        if res.weak is None or not bool(torch.isfinite(res.weak_size).any()):
            return torch.zeros(H.shape[0], dtype=H.dtype, device=H.device)
        m, l = self.problem.plant.ninputs, self.problem.nz
        eps = torch.finfo(H.dtype).eps
        size = torch.nan_to_num(res.weak_size, nan=math.inf)                     # (batch, W)
        step = res.weak * (eps / size).unsqueeze(1) * res.theta.norm(dim=-1).reshape(-1, 1, 1)
        dH = theta_to_kernel(step.transpose(1, 2), l)                            # (batch, W, l, l)
        Huu = H[:, -m:, -m:].unsqueeze(1)
        dK, _ = torch.linalg.solve_ex(Huu.expand(-1, dH.shape[1], -1, -1),
                                      dH[..., -m:, :-m] - dH[..., -m:, -m:] @ torch.nan_to_num(K).unsqueeze(1))
        rel = dK.abs().flatten(2).amax(-1) / K.abs().flatten(1).amax(-1, keepdim=True).clamp_min(1e-300)
        return torch.nan_to_num(rel, nan=0.0).amax(-1)

    def step(self) -> IterationInfo:
        """One iteration: collect data under the current gain, then :meth:`learn` from them
        (under the guard's watch, where there is one).

        Returns
        -------
        IterationInfo
            ``N_j`` and, per episode ``(batch,)``, ``dH``, ``rank``, ``cond`` and ``active``
            (the rule may add fields: :meth:`.rules.UpdateRule.finish`).
        """
        if self.guard is not None:
            return self.guard.run(self, self._iterate)
        return self._iterate()

    def _iterate(self) -> IterationInfo:
        active = self.active.cpu().clone()
        self.last = self.rule.finish(self, active, self._collect_and_learn())
        return self.last

    def _collect_and_learn(self) -> IterationInfo:
        N_j = self.horizon()
        if self.settings.restart and self.settings.schedule == "window_start" and self.iteration > 0:
            self.restart_behaviour()
        if self.kept_rows is not None:     # learner.reuse: the new rows join the kept ones
            data, self.state, self.k = collect(self.settings.schedule, self.problem, self.state, self.k,
                                               self.K, self.probing, self.settings.samples, N_j,
                                               lead=self.settings.lead, segment=self.segment())
            self.kept_rows.add(data, self.active)
            H_new, res = self.sweep_kept()
            return self.learn(data, N_j, solved=(H_new, res, data.z))
        idx = self.active_only(self.active)
        if idx is None:
            data, self.state, self.k = collect(self.settings.schedule, self.problem, self.state, self.k,
                                               self.K, self.probing, self.settings.samples, N_j,
                                               lead=self.settings.lead, segment=self.segment())
            return self.learn(data, N_j)
        with ActiveSubset(self, idx):  # finished episodes leave the batch (learning/active.py)
            data, self.state, self.k = collect(self.settings.schedule, self.problem, self.state, self.k,
                                               self.K, self.probing, self.settings.samples, N_j,
                                               lead=self.settings.lead, segment=self.segment())
            H_sub, res = self.solve(data)
        batch = self.problem.batch
        H_new = self.H.clone()
        H_new[idx] = H_sub
        res = scatter_result(res, idx, batch, self.monitor.rank, self.monitor.cond)
        z = data.z.new_zeros(batch, *data.z.shape[1:])
        z[idx] = data.z
        return self.learn(data, N_j, solved=(H_new, res, z), idx=idx)

    def learn(self, data: Transitions, N_j: int, solved: tuple | None = None,
              idx: torch.Tensor | None = None) -> IterationInfo:
        """Solve from ``data`` and update the still-active episodes.

        The iteration's work after collection, also fed rows read from a log
        (torch_msql.run.fit).

        Parameters
        ----------
        data : Transitions
            Rows of ``N_j`` steps: ``z (batch, rows, l)``, ``cost (batch, rows)``,
            ``zp_end (batch, rows, nzp)``, ``discount (batch,)``.
        N_j : int
            The steps of each row.
        solved : tuple, optional
            ``(H_new (batch, l, l), res, z (batch, rows, l))`` already solved on the active
            episodes ``idx`` alone and scattered back to the whole batch (:meth:`step`).
        idx : torch.Tensor, optional
            ``(k,)``: the episodes ``solved`` was solved on.

        Returns
        -------
        IterationInfo
            ``N_j`` and, per episode ``(batch,)``, ``dH``, ``rank``, ``cond`` and ``active``.
        """
        active = self.active.clone()
        ran = (self.H.clone(), self.K.clone())         # the kernel and gain the data ran under
        H_new, res, z = solved if solved is not None else (*self.rule.solve(self, data), self.monitored(data))
        self.transitions += active.cpu().long() * data.steps
        grown = self.monitor.grown(z, active)          # behaviour beyond the divergence bound
        K_new = greedy_gain(H_new, self.problem.plant.ninputs)
        finite_H = torch.isfinite(H_new).flatten(1).all(-1)
        finite_K = torch.isfinite(K_new).flatten(1).all(-1)
        resolution = self.gain_resolution(res)
        # Below float64 an iteration whose K the precision cannot resolve is not used (its gain
        # would be mostly rounding); the episode stops as precision_limited.
        unresolved = (resolution > UNRESOLVED) & (torch.finfo(H_new.dtype).eps > torch.finfo(torch.float64).eps)
        # A gain the data show to be unsafe is not adopted (.safety): held episodes back off
        # towards the last safe kernel instead of diverging; grown without one is a fault.
        adoption = self.rule.judge(self, active, ran, grown, H_new, res, self.monitor.size(z),
                                   self.running_loop(z, ran[1]))
        held, grown = adoption.held, adoption.grown
        finite = res.finite & finite_H & finite_K & ~grown & ~unresolved
        undetermined = self.undetermined(res)
        change = self.determined(H_new - self.H, undetermined).abs()
        dH = change.flatten(1).amax(-1)
        dH = torch.where(finite, dH, torch.full_like(dH, float("nan")))
        dK = (K_new - self.K).abs().flatten(1).amax(-1)
        dH = torch.where(held, torch.full_like(dH, float("nan")), dH)
        update = active & finite & ~held
        self.H = torch.where(update.reshape(-1, 1, 1), H_new, self.H)
        self.K = torch.where(update.reshape(-1, 1, 1), K_new, self.K)
        self.rule.hold(self, adoption)
        if self.kept_rows is not None:
            # The rows of a gain shown unsafe are kept (the gain is not): a one-step row is exact
            # whatever gain ran it, and under measurement noise of a fixed size the grown signals
            # are the best excited (measured: issue 21's noise study; discarding them did not help
            # the episode of benchmarks/noise_reuse.py that ends on an unstable gain).
            self.kept_rows.commit()
        scale = H_new.abs().flatten(1).amax(-1)
        Kmax = K_new.abs().flatten(1).amax(-1)
        sensitivity = self.gain_sensitivity(H_new, Kmax)
        plain = self.tolerance()
        # All of H but its reference block settled to learner.tol itself (not to eps cond: the
        # block's recursion is exact, the rest must be as settled as where nothing limits it).
        # Value iteration's own step only: the closure below reads the block's recursion off one
        # step, which neither kept rows' sweeps nor the hybrid's or policy iteration's steps are.
        ref = self.reference_block() if self.rule.plain and self.kept_rows is None else None
        rest_settled = torch.zeros_like(update)
        if ref is not None:
            rest = change.clone()
            rest[:, ref, ref] = 0.0
            dH_rest = rest.flatten(1).amax(-1)
            rest_settled = update & (dH_rest <= plain * scale) & (dK <= plain * scale * sensitivity)

        def settled_at(cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            # Settled: the determined part of H and K changed by at most tol, or by what the solve
            # can resolve (relative forward error eps cond of a least squares that fits exactly).
            tol = torch.clamp(torch.finfo(H_new.dtype).eps * cond.to(H_new.dtype), min=plain)
            tol = torch.nan_to_num(tol, nan=plain)
            return update & (dH <= tol * scale) & (dK <= tol * scale * sensitivity) | rest_settled, tol

        last = self.iteration + 1 >= self.settings.max_iterations
        if res.bracket is not None:
            # cond only bracketed: found exactly where the upper bound could settle the episode,
            # and where this is its last record (it fails, or the iteration limit is reached)
            could, _ = settled_at(res.bracket.hi)
            res = with_exact_cond(res, active & (could | ~finite | last))
            resolution = self.gain_resolution(res)      # what the record keeps (float64: no decision)
        settled, tol = settled_at(res.cond)
        if ref is not None:
            # the block, left out above, is set to the fixed point of its own recursion
            closing = settled & ~self.converged & (dH > tol * scale)
            if bool(closing.any()):
                closed = self.closed_reference_block(ran[0], self.H, N_j, ref)
                self.H = torch.where(closing.reshape(-1, 1, 1), closed, self.H)
        self.converged |= settled
        self.failed |= active & ~finite
        if self.lazy_weak():
            res = self.weak_for(res, active & (self.converged | self.failed | last), idx)
            self._kept = None
        weak = self.weak_limit(res, H_new, K_new)
        # the data of a gain shown unsafe are discarded: not recorded either
        self.monitor.record(self.iteration + 1, active & ~adoption.back, res, self.invariants, undetermined, dH, scale,
                            dK, Kmax, grown, res.finite, finite_H, finite_K, weak, tol,
                            resolution, unresolved, self.probing_share(z, ran[1]))
        self.iterations += active.cpu().long()
        self.iteration += 1
        if idx is not None:            # no new data for the finished episodes: no dH either
            dH = torch.where(active, dH, torch.full_like(dH, float("nan")))
        self.last = IterationInfo(self.iteration, N_j, dH, res.rank, res.cond, active)
        return self.last

    def probing_share(self, z: torch.Tensor, K: torch.Tensor) -> torch.Tensor | None:
        """``(batch,)``: ``|u(k) + K zp| / |u(k)|`` over the rows ``z (batch, rows, l)`` collected
        under the gain ``K (batch, m, nzp)``: the share of the actions that the running gain did
        not choose, the probing (the status's advice on fast sampling reads it). None for rows
        from a log (``K`` did not run them)."""
        if self.probing is None or self.fixed_rows is not None:
            return None
        m = self.problem.plant.ninputs
        z = torch.nan_to_num(z.detach(), nan=0.0, posinf=0.0, neginf=0.0)
        e = applied_probing(z, torch.nan_to_num(K.to(z.dtype)), m)
        size = z[..., -m:].flatten(1).norm(dim=-1)
        return (e.flatten(1).norm(dim=-1) / size.clamp_min(torch.finfo(z.dtype).tiny)).cpu()

    # -- safe adoption (issue 13, .safety) -------------------------------------------------------
    def running_loop(self, z: torch.Tensor, K: torch.Tensor) -> tuple | None:
        """``(radius, determined, resolved, steps)``: the spectral radius of the loop of the gain
        ``K`` that ran, from its behaviour rows ``z (batch, rows, l)``, whether the data determine
        and resolve it (:func:`.safety.loop_radius`), and the behaviour steps of one restarted
        piece; None where the rows are not pieces of consecutive behaviour steps (restarts only:
        window_start with restart, not a log)."""
        if not self.restarts:
            return None
        lengths = _segment_lengths(z.shape[1], self.segment())
        r = self.problem.recon
        radius, determined, resolved = loop_radius(z, K, r.window, r.ninputs, r.noutputs, lengths)
        return radius.cpu(), determined.cpu(), resolved.cpu(), max(lengths) + r.window + 1

    def grew(self, active: torch.Tensor, size: torch.Tensor, loop: tuple | None) -> tuple[torch.Tensor, dict]:
        """``(unsafe (batch,), reasons)``: where the data resolve the running gain's loop
        (``loop``: :meth:`running_loop`'s), that loop grows its own signals past the hold bound
        over one piece (its radius to the piece's steps): a stable gain's transient from rest (a
        set point reached from x0 grows the signals 10-900x) is not growth of the loop. Elsewhere
        (noisy data, a log) the signals grew past the bound (``size``: this iteration's max|z|
        over the initial size). ``reasons``: a text per unsafe episode."""
        limit = hold_limit(self.settings.divergence_limit)
        unsafe = active.cpu() & (size.cpu() > limit)
        if loop is not None:
            radius, _, resolved, steps = loop
            loop_grows = loop_growth(radius, steps) > limit
            unsafe = active.cpu() & torch.where(resolved, loop_grows, unsafe)   # resolved: the loop decides
        reasons = {}
        for b in torch.nonzero(unsafe).flatten().tolist():
            reasons[b] = (loop_growth_reason(float(size[b]), float(loop[0][b]), loop[3], limit)
                          if loop is not None and bool(loop[2][b]) else growth_reason(float(size[b]), limit))
        return unsafe.to(active.device), reasons

    @property
    def restarts(self) -> bool:
        """Each iteration's behaviour starts afresh from x0 (window_start with restart). Never on
        rows from a log (no behaviour state, :mod:`torch_msql.run.fit`): the next iteration sees
        the same rows, so an update held there would be held for good."""
        return self.settings.schedule == "window_start" and self.settings.restart and self.state is not None

    def lazy_weak(self) -> bool:
        """Plain value iteration finds the weak directions (an SVD with vectors) only for the
        episodes whose last iteration this is: they only describe the result (status details,
        the weak limit on K), and most rows of a high-order plant have one. The other rules, and
        the guard (which ends episodes after the solve), find them every iteration."""
        return self.plain

    def weak_for(self, res: LstsqResult, mask: torch.Tensor, idx: torch.Tensor | None) -> LstsqResult:
        """``res`` with the weak directions of the episodes ``mask (batch,)`` from what the last
        solve kept (of the episodes ``idx`` when it ran on those alone): the numbers finding
        them in the solve gives (tests/learning/test_lazy_weak.py)."""
        batch, f = mask.shape[0], res.theta.shape[-1]
        weak = torch.zeros(batch, f, MAX_WEAK, dtype=res.theta.dtype, device=res.theta.device)
        size = torch.full((batch, MAX_WEAK), float("nan"), dtype=res.theta.dtype, device=res.theta.device)
        full = torch.nonzero(mask).flatten()
        if len(full):
            pos = full if idx is None else torch.searchsorted(idx.to(full.device), full)
            weak[full], size[full] = weakest_of(self._kept, pos)
        return res._replace(weak=weak, weak_size=size)

    def active_only(self, active: torch.Tensor) -> torch.Tensor | None:
        """The active episodes' indices where the finished ones can leave the batch without
        changing a result (:mod:`.active`), else None: plain value iteration (another rule solves
        its own way), a linear plant without step hooks, a behaviour restarted every iteration."""
        st = self.settings
        if not active_mod.ENABLED or bool(active.all()) or not bool(active.any()) or self.kept_rows is not None \
                or not self.rule.plain or st.schedule != "window_start" or not st.restart or not fusable(self.problem):
            return None
        return torch.nonzero(active).flatten()

    def gain_resolution(self, res: LstsqResult) -> torch.Tensor:
        """``(batch,)`` relative accuracy to which the working precision resolves K: the solve's
        error, about ``eps cond max|scaled|``, over the largest coefficient of a feature with
        u[k] (in the coordinates the solver saw). In the paper's experiment the probing's part
        of the targets is about 1e-5 of the reference's, which float32 (eps 1.2e-7) cannot see."""
        m, l = self.problem.plant.ninputs, self.problem.nz
        if res.scaled is None:                  # a solve without Bellman features (identify)
            return torch.full_like(res.cond, float("nan"), dtype=self.H.dtype)
        sol = res.scaled.abs()
        gain = sol[:, gain_features(l, m, sol.device)].amax(-1)
        eps = torch.finfo(sol.dtype).eps
        return eps * res.cond.to(sol.dtype) * sol.amax(-1) / gain.clamp_min(torch.finfo(sol.dtype).tiny)

    def reference_block(self) -> slice | None:
        """The rows (and columns) of w[k-N] in zp = [ubar; ybar; w[k-N]], H's reference block;
        None where there is none (q = 0, the servo error system) or z has another layout.

        That block is the value of the reference alone: no input changes it, so its error
        enters only itself in the next target (scaled by gamma^N F^N) and never K or the cost.
        It settles at gamma^N per iteration, which with gamma 0.99 takes hundreds of iterations
        after K is exact (issue 20: the two tanks and the buck converter), so the stopping rule
        does not wait on it where the rest of H has settled to learner.tol; the history's dH and
        H's error still include it.
        """
        pr = self.problem
        start, q = (pr.plant.ninputs + pr.plant.noutputs) * pr.window, pr.exo.nstates
        if q == 0 or start + q + pr.plant.ninputs != pr.nz:
            return None
        return slice(start, start + q)

    def closed_reference_block(self, H_old: torch.Tensor, H_new: torch.Tensor, N_j: int,
                               block: slice) -> torch.Tensor:
        """``H_new (batch, l, l)`` with its reference ``block`` (:meth:`reference_block`) at the
        fixed point of that block's own value-iteration recursion.

        Once the rest of H has settled, one iteration maps the block as ``Hww' = A + d G' Hww G``
        with ``G = F^N_j`` (w[k-N] of the next row's zp is ``F^N_j`` times this row's), ``d =
        gamma^N_j`` the rows' discount and A fixed; A is read off the last iteration (``H_old`` to
        ``H_new``) and the fixed point ``X = sum_k d^k (G^k)' A G^k`` is the Stein equation's
        solution (:func:`~torch_msql.system.policy_cost.stein`; finite since sqrt(gamma) F is
        stable). It is what the iterations would reach, gamma^-N_j times fewer of them later: K
        does not depend on it.

        Parameters
        ----------
        H_old, H_new : torch.Tensor
            ``(batch, l, l)``: the kernel the iteration's targets came from, and its result.
        N_j : int
            The iteration's steps per row.
        block : slice
            The reference block's rows and columns.

        Returns
        -------
        torch.Tensor
            ``(batch, l, l)``.
        """
        pr, w = self.problem, block
        q, batch = w.stop - w.start, H_new.shape[0]
        G = torch.linalg.matrix_power(pr.exo.F.to(H_new.dtype).expand(batch, q, q), N_j)
        d = pr.gamma.to(H_new.dtype) ** N_j
        A = H_new[:, w, w] - d.reshape(-1, 1, 1) * G.transpose(-1, -2) @ H_old[:, w, w] @ G
        X, finite = stein(G, A, d)
        ok = finite & torch.isfinite(X).flatten(1).all(-1)
        out = H_new.clone()
        out[:, w, w] = torch.where(ok.reshape(-1, 1, 1), X, H_new[:, w, w])
        return out

    def gain_sensitivity(self, H: torch.Tensor, Kmax: torch.Tensor) -> torch.Tensor:
        """Bound on max|dK| per unit max|dH|.

        From dK = Huu^-1 (dH_u,zp - dHuu K): ``||Huu^-1||_inf (1 + m max|K|)``. K has settled to
        what the tolerance on H implies when max|dK| <= tol max|H| times this.

        Parameters
        ----------
        H : torch.Tensor
            ``(batch, l, l)``: a kernel.
        Kmax : torch.Tensor
            ``(batch,)``: max|K| of its gain.

        Returns
        -------
        torch.Tensor
            ``(batch,)`` (NaN where Huu is singular).
        """
        m = self.problem.plant.ninputs
        inv, info = torch.linalg.inv_ex(H[:, -m:, -m:])
        norm = torch.linalg.matrix_norm(inv, ord=float("inf"))
        norm = torch.where(info == 0, norm, torch.full_like(norm, float("nan")))
        return norm * (1 + m * Kmax)

    @staticmethod
    def determined(dH: torch.Tensor, undetermined: torch.Tensor) -> torch.Tensor:
        """``dH`` without its component along the undetermined directions.

        Parameters
        ----------
        dH : torch.Tensor
            ``(batch, l, l)``: a change of the kernel.
        undetermined : torch.Tensor
            ``(batch, f, e)``: directions in the feature coordinates.

        Returns
        -------
        torch.Tensor
            ``(batch, l, l)``.
        """
        if not bool((undetermined != 0).any()):
            return dH
        theta = project_out(kernel_to_theta(dH), undetermined)
        return theta_to_kernel(theta, dH.shape[-1])

    # -- status -------------------------------------------------------------------------------
    def status_flags(self) -> dict:
        """What applies to each episode (status -> ``(batch,)`` bool): the monitor's record, the
        safety's held_gain (the last update was not adopted and the episode did not converge),
        the rule's and the guard's; :meth:`status` resolves them once.

        Returns
        -------
        dict
            Status -> ``(batch,)`` bool.
        """
        flags = merge_flags(self.monitor.flags(self.converged, self.settings.cond_limit),
                            {Status.HELD_GAIN: self.safety.last & ~self.converged.cpu()})
        flags = merge_flags(flags, self.rule.status_flags(self, flags))
        return flags if self.guard is None else merge_flags(flags, self.guard.status_flags())

    def status_details(self, verdict: torch.Tensor | None = None) -> list[dict]:
        """Per episode: the status, a one-line message and the numbers behind it.

        Parameters
        ----------
        verdict : torch.Tensor, optional
            ``(batch,)`` bool: the learned gain failed its evaluation (:meth:`status`).

        Returns
        -------
        list of dict
            ``batch`` records with ``status``, ``message`` and the numbers (rank, condition
            number, last dH, signal growth, undetermined directions, ``held``).
        """
        st = self.settings
        details = self.monitor.details(self.status(verdict), tol=self.tolerance(), cond_limit=st.cond_limit,
                                       max_iterations=st.max_iterations, noise=self.problem.noise is not None)
        for b, d in enumerate(details):
            if d["status"] == Status.HELD_GAIN:
                at_safe = int(self.safety.streak[b]) > MAX_BACKTRACKS
                d["message"] = message(
                    Status.HELD_GAIN, iteration=int(self.safety.iteration[b]), detail=self.safety.reason[b],
                    advice=("K is the last safe gain" if at_safe else "K was backed off halfway towards the last "
                            "safe gain") + " (the last that ran a whole iteration within the bound). Raise "
                    "learner.samples if the data are noisy (more rows average the noise out). " + DIVERGED_ADVICE)
            elif int(self.safety.count[b]):
                d["message"] += "; " + self.safety.note(b)
            d["held"] = int(self.safety.count[b])
        if st.schedule == "every_step" and st.beta > 0:
            for d in details:
                if d["status"] == Status.NOT_CONVERGED:
                    d["message"] += ("; under the every_step schedule the multistep target is "
                                     "biased (probing inside the windows), so dH need not reach "
                                     "tol: use window_start or bursts")
        self.rule.describe(self, details)
        if self.guard is not None:
            self.guard.describe(details)
        return details

    def result_extras(self) -> dict:
        """The guard's report for result.json, where there is a guard (:meth:`.guard.Guard.report`).

        Returns
        -------
        dict
            ``{"guard": {...}}`` or ``{}``.
        """
        return {} if self.guard is None else {"guard": self.guard.report()}

    # -- persistence --------------------------------------------------------------------------
    def relearn(self, mask: torch.Tensor) -> None:
        """Learn again from the current H and K in some episodes (online mode, after a plant change).

        As :meth:`IterativeLearner.relearn`; the kept rows of those episodes are of the plant
        before the change, so they are dropped.

        Parameters
        ----------
        mask : torch.Tensor
            ``(batch,)`` bool: the episodes to learn again.
        """
        super().relearn(mask)
        if self.kept_rows is not None:
            self.kept_rows.clear(mask)
        self.rule.relearn(self, mask)

    def state_dict(self) -> dict:
        """The learner's whole state, for a checkpoint (tensors and plain values only).

        Returns
        -------
        dict
            H, K, the progress counters, the behaviour state, the monitor's and the safety's
            state (and the kept rows, where kept).
        """
        sd = {"H": self.H, **self.progress_state(), **self.behaviour_state(),
              "monitor": self.monitor.state_dict(), "safety": self.safety.state_dict()}
        if self.kept_rows is not None:
            sd["kept_rows"] = self.kept_rows.state_dict()
        sd.update(self.rule.state_dict())
        if self.guard is not None:
            sd.update(self.guard.state_dict())
        return sd

    def load_state_dict(self, sd: dict) -> None:
        """Restore what :meth:`state_dict` returned.

        Parameters
        ----------
        sd : dict
            A :meth:`state_dict` of a learner of the same problem and settings.
        """
        self.H = sd["H"]
        self.load_progress(sd)
        self.load_behaviour(sd)
        if "monitor" in sd:
            self.monitor.load_state_dict(sd["monitor"])
        if "safety" in sd:
            self.safety.load_state_dict(sd["safety"])
        if self.kept_rows is not None and "kept_rows" in sd:
            self.kept_rows.load_state_dict(sd["kept_rows"])
        self.rule.load_state_dict(sd)
        if self.guard is not None:
            self.guard.load_state_dict(sd)
