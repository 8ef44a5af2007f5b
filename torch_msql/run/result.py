"""The outcome of a learning run: :class:`Result`, and the one builder of its fields.

``result.json`` of ``train`` and ``fit``, and what :func:`torch_msql.learn` returns, are the same
fields built by :func:`result_fields`: the learned H and K per episode, the truth they are measured
against (H*, K* of the plant's model or of the validation model; null without one), the errors,
the exact excess cost J(K)/J(K*) - 1, the closed-loop radii, the noise-free evaluation, how well
K tracks, the status of each episode with its message, and the history of the iterations.
:class:`Result` wraps those fields with typed, numpy views (``.K``, ``.H``, ``.status``, ``.truth``)
and the learned controller (``.controller()``).
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from ..errors import MsqlInputError
from ..formatting import JsonRecord, json_floats as _floats
from ..learning.base import max_abs_error as _max_abs
from ..learning.status import Status
from ..learning.verdicts import add_verdict_notes, evaluation_limits, evaluation_verdicts
from ..system.control_io import ControllerMatrices, controller_matrices, controller_to_control
from ..system.evaluation import closed_loop_radius, evaluation_rms
from ..system.fused import subproblem
from ..system.policy_cost import CostReport, LoopMaps, cost_report, initial_moment, loop_maps, policy_cost
from ..system.protocol import model_problem
from ..system.tracking import tracking_ratio

__all__ = ["Result", "Truth", "result_fields", "merge_result_fields", "EPISODE_FIELDS",
           "history_record", "IterationCost", "cost_fields",
           "tracking_fields", "internal_model_fields", "TIMING_FIELDS", "COST_INITIAL_STATE"]

# result.json fields that measure time; everything else is bit-identical for the same config
TIMING_FIELDS = ("learn_time_s", "wall_time_s")

# The initial-state distribution of the excess cost (system/policy_cost.py), as result.json states it.
COST_INITIAL_STATE = ("consistent windows: x ~ N(0, a^2 I), w ~ N(0, a^2 I), the N inputs filling the window "
                      "~ N(0, a^2 I), a = |w0| (the reference amplitude)")


# -- the pieces of the fields ------------------------------------------------------------------
def truth_error(learned: torch.Tensor, truth, name: str):
    """max|learned - truth.<name>| per episode as JSON floats; None without a truth (no model)."""
    return None if truth is None else _floats(_max_abs(learned, getattr(truth, name)))


def truth_part(truth, name: str):
    """``truth.<name>`` as JSON floats, or None when there is no truth."""
    return None if truth is None else _floats(getattr(truth, name))


def relative_errors(errors, scales):
    """``errors[b] / scales[b]`` per episode (None where either is None), or None without both."""
    if errors is None or scales is None:
        return None
    return [None if e is None or s is None or s == 0 else e / s for e, s in zip(errors, scales)]


def cost_fields(problem, K, truth, full: bool = True) -> dict:
    """The excess discounted cost J(K)/J(K*) - 1 (null: infinite, sqrt(gamma) rho >= 1) and the
    closed-loop stability (spectral radius below 1) per episode, exact from the model; ``full``:
    also J(K), J(K*) and the initial-state distribution (result.json). None without a truth."""
    model = model_problem(problem) if problem is not None else None   # the plant's own model, or validation's
    if truth is None or model is None:
        return {"excess_cost": None, "closed_loop_stable": None}
    m = model.plant.ninputs
    return _cost_json(cost_report(model, K, truth.K, truth.H[:, -m:, -m:]), full)


def _cost_json(report, full: bool) -> dict:
    """:func:`cost_fields` of a :class:`~..system.policy_cost.CostReport`."""
    out = {"excess_cost": _floats(report.excess), "closed_loop_stable": report.stable.cpu().tolist()}
    if full:
        out["policy_cost"] = {"cost": _floats(report.cost), "cost_star": _floats(report.cost_star),
                              "finite": report.finite.cpu().tolist(), "initial_state": COST_INITIAL_STATE}
    return out


class IterationCost:
    """The cost fields of each history record (:func:`cost_fields`) for a run on ``problem`` with
    ``truth``: recomputed only for the episodes whose K changed since the previous call (a
    finished episode's K stands still), with the initial moment, the loop of K*, its closed-loop
    radius and J(K*) computed once. The whole per-episode report is kept, so result.json's cost
    fields and closed-loop radii of the final K (the last record's K) and of K* are not computed
    a second time. Two Lyapunov solves per episode per record were a quarter of a 4,096-episode
    sweep (benchmarks/sweep.py)."""

    def __init__(self, problem, truth):
        self.model = model_problem(problem) if truth is not None else None
        self.truth, self.K, self.report = truth, None, None
        if self.model is not None:
            self.Sigma0 = initial_moment(self.model)
            self.star = loop_maps(self.model, truth.K)
            self.radius_star = closed_loop_radius(self.model, truth.K)       # result.json's too
            self.J_star = policy_cost(self.model, truth.K, self.Sigma0, radius=self.radius_star)

    def _update(self, K: torch.Tensor) -> None:
        """Bring :attr:`report` (a :class:`CostReport` on the CPU) up to ``K (batch, m, nzp)``."""
        K = K.detach()
        if self.K is None:
            idx = torch.arange(K.shape[0])
            inf = torch.full((K.shape[0],), math.inf, dtype=K.dtype)
            false = torch.zeros(K.shape[0], dtype=torch.bool)
            self.report = CostReport(inf, inf.clone(), self.J_star.cpu().clone(), inf.clone(), false, false.clone())
        else:                      # NaN rows count as changed (recomputed: inf, unstable)
            idx = torch.nonzero(~(K == self.K).flatten(1).all(-1)).flatten().cpu()
        if len(idx):
            whole = len(idx) == K.shape[0]
            dev = idx.to(K.device)
            model = self.model if whole else subproblem(self.model, dev)
            star = self.star if whole else LoopMaps(*(t[dev] for t in self.star))
            t, m = self.truth, self.model.plant.ninputs
            new = cost_report(model, K[dev], t.K[dev], t.H[dev, -m:, -m:], self.Sigma0[dev], self.J_star[dev],
                              star=star)
            for old, part in zip(self.report, new):
                old[idx] = part.cpu()
        self.K = K.clone()

    def __call__(self, K: torch.Tensor, full: bool = False) -> dict:
        """:func:`cost_fields` of ``K (batch, m, nzp)``, JSON-ready."""
        if self.model is None:
            return {"excess_cost": None, "closed_loop_stable": None}
        self._update(K)
        return _cost_json(self.report, full)

    def radius(self, K: torch.Tensor) -> torch.Tensor | None:
        """:func:`closed_loop_radius` of ``K`` ``(batch,)`` as the report computed it; None where
        it has none for it (no truth, a K that is not finite: the report says inf there)."""
        if self.model is None or not bool(torch.isfinite(K).all()):
            return None
        self._update(K)
        return self.report.radius


def history_record(info, learner, truth, cost: IterationCost | None = None) -> dict:
    """One iteration's line of the history (errors None without a truth); ``cost``: the run's
    :class:`IterationCost` (None: computed afresh)."""
    costs = cost(learner.K) if cost is not None else cost_fields(learner.problem, learner.K, truth, full=False)
    return JsonRecord({
        "iteration": info.iteration, "N_j": info.N_j, "dH": _floats(info.dH),
        "H_error": truth_error(learner.H, truth, "H"),
        "K_error": truth_error(learner.K, truth, "K"),
        **costs,
        "rank": info.rank.cpu().tolist(), "cond": _floats(info.cond),
        **(info.history() if hasattr(info, "history") else {}),    # hybrid: its phase decisions
    })


def tracking_fields(model, K: torch.Tensor, truth) -> dict | None:
    """How well K and K* track (:func:`~torch_msql.system.tracking.tracking_ratio`): the steady-state
    RMS(e)/RMS(r) of each on the model (None without one)."""
    if model is None:
        return None
    star = _floats(tracking_ratio(model, truth.K)) if truth is not None else None
    return {"ratio": _floats(tracking_ratio(model, K)), "ratio_star": star}


def internal_model_fields(problem) -> dict | None:
    """The servo controller's internal model for the export: phi's ``a`` and ``Cr`` per episode."""
    if problem is None or problem.servo is None:
        return None
    return {"a": _floats(problem.servo.model.a), "Cr": _floats(problem.servo.exo.Cr.expand(problem.batch, -1, -1))}


def truth_source(config: dict, truth) -> str | None:
    """Where H*, K* come from: "plant" (its model), "validation" (validation.kind), or None."""
    if truth is None:
        return None
    return "validation" if config.get("validation", {}).get("kind", "none") != "none" else "plant"


# -- the one builder ---------------------------------------------------------------------------
def result_fields(config: dict, problem, truth, learner, history: list, run_state: str, learn_time: float,
                  evaluate: bool, cost: IterationCost | None = None, *, schedule: str | None = None,
                  source: str | None = None) -> dict:
    """The fields of result.json (and of :class:`Result`) for ``learner`` after a run.

    ``problem``: what the learned gain is judged on, the plant itself (``train``, ``learn``) or the
    validation model (``fit``; None without one); ``truth``: its H*, K* (None: no model);
    ``evaluate``: run the noise-free evaluation rollouts; ``cost``: the run's :class:`IterationCost`
    (None: the cost fields computed afresh); ``schedule``: the probing schedule to state (default
    the config's); ``source``: where the truth comes from (default from the config).
    """
    ev = config["evaluation"]
    evaluation, failed, notes = None, None, None
    # the closed-loop radius needs a model: the plant's own, or validation's (else None)
    model = model_problem(problem) if problem is not None else None
    learned = cost.radius(learner.K) if cost is not None else None
    if model is not None and learned is None:
        learned = closed_loop_radius(model, learner.K)
    radius = _floats(learned) if model is not None else None
    star = None
    if truth is not None:
        star = cost.radius_star if cost is not None and cost.model is not None else closed_loop_radius(model, truth.K)
    radius_star = _floats(star) if star is not None else None
    if evaluate and problem is not None:
        # on the plant itself (a plant without a model: from its reset(), as it is, nonlinear too);
        # a linear plant's in closed form (system/evaluation.evaluation_rms)
        rms = _floats(evaluation_rms(problem, learner.K, ev["steps"], ev["tail"]))
        rms_star = _floats(evaluation_rms(problem, truth.K, ev["steps"], ev["tail"])) if truth is not None else None
        evaluation = {"steps": ev["steps"], "tail": ev["tail"], "tracking_rms": rms,
                      "tracking_rms_star": rms_star}
        # a learned gain that blows up the rollout or the loop is never ok, whichever learner
        # learned it; where K* blows it up too, the plant is to blame, not the learner
        failed, notes = evaluation_verdicts(rms, evaluation_limits(learner, problem), tracking_rms_star=rms_star,
                                            radius=radius, radius_star=radius_star)
    details = learner.status_details(verdict=failed)
    if notes is not None:
        add_verdict_notes(details, failed, notes, learner.status())
    monitor = learner.monitor
    H_det = monitor.determined_error(learner.H, truth.H) if monitor is not None and truth is not None else None
    fields = {
        "name": config["name"],
        "method": config["learner"]["method"],
        "schedule": schedule or config["learner"]["exploration"]["schedule"],
        "run_state": run_state,
        "episodes": learner.H.shape[0],
        "iteration": int(learner.iteration),
        "H": _floats(learner.H), "K": _floats(learner.K),
        "H_star": truth_part(truth, "H"), "K_star": truth_part(truth, "K"),
        "H_error": truth_error(learner.H, truth, "H"),
        "H_error_determined": _floats(H_det) if H_det is not None else None,
        "K_error": truth_error(learner.K, truth, "K"),
        **(cost(learner.K, full=True) if cost is not None else cost_fields(problem, learner.K, truth)),
        "converged": learner.converged.cpu().tolist(),
        "status": [d["status"] for d in details],
        "status_detail": details,
        "iterations": learner.iterations.tolist(),
        "transitions": learner.transitions.tolist(),
        "riccati_residual": truth_part(truth, "residual"),
        # Spectral radius of the undiscounted closed loop: a discounted optimum need not be
        # below 1 (the cost only asks sqrt(gamma) radius < 1), so it is reported, not assumed.
        "closed_loop_radius": {"learned": radius, "optimal": radius_star},
        "truth": None if truth is None else source or truth_source(config, truth),
        "history": history,
        "evaluation": evaluation,
        "formulation": config["cost"].get("formulation", "lqt"),
        "tracking": tracking_fields(model, learner.K, truth),
        "internal_model": internal_model_fields(problem),
        "learn_time_s": learn_time,
    }
    fields.update(learner.result_extras())
    return fields


# -- which fields are per episode, and the merge of pieces ---------------------------------------
# result.json's fields with one entry per episode, in episode order, as result_fields builds them
# (dotted paths into its sections; a learner's own section under its name): a shard merge
# concatenates exactly these. Every other field must agree across the pieces (else it is listed
# per piece). tests/run/test_sharded.py checks the list against the results of every method.
EPISODE_FIELDS = frozenset({
    "H", "K", "H_star", "K_star", "H_error", "H_error_determined", "K_error", "excess_cost",
    "closed_loop_stable", "converged", "status", "status_detail", "iterations", "transitions",
    "riccati_residual", "policy_cost.cost", "policy_cost.cost_star", "policy_cost.finite",
    "closed_loop_radius.learned", "closed_loop_radius.optimal",
    "evaluation.tracking_rms", "evaluation.tracking_rms_star", "tracking.ratio", "tracking.ratio_star",
    "internal_model.a", "internal_model.Cr",
    "validation_check.residual", "validation_check.best_linear_residual", "validation_check.noise_bound",
    "validation_check.mismatch",
    "guard.bound", "guard.tripped", "guard.tripped_at_iteration", "guard.peak_output", "guard.K_safe",
    "guard.K_tripped", "bptt.plant_steps", "bptt.loss",
})
# Lists of per-iteration records, and the fields of a record that are per episode (None: all of
# its lists); a piece that stopped earlier gives None for its episodes in the later records.
ITERATION_RECORDS = {
    "history": frozenset({"dH", "H_error", "K_error", "excess_cost", "closed_loop_stable", "rank", "cond",
                          "phase", "admissible", "admissibility_margin"}),
    "critic.losses": None,
}
def _per_piece(values: list):
    """One value where all pieces agree, else the list of the pieces' values."""
    return values[0] if all(v == values[0] for v in values) else values


def _merge_records(histories: list, sizes: list[int], fields: frozenset | None) -> list[dict]:
    merged = []
    for j in range(max((len(h) for h in histories), default=0)):
        template = next(h[j] for h in histories if j < len(h))
        per_episode = set(template) if fields is None else fields & set(template)
        # a stopped piece's episodes: None in the per-episode lists (a field that is None in the
        # record, e.g. an error without a truth, stays None)
        records = [h[j] if j < len(h) else {k: [None] * n if k in per_episode and isinstance(v, list) else v
                                            for k, v in template.items()}
                   for h, n in zip(histories, sizes)]
        merged.append({k: [x for r in records for x in r[k]] if k in per_episode and
                       all(isinstance(r[k], list) for r in records) else _per_piece([r[k] for r in records])
                       for k in template})
    return merged


def _merge_at(path: str, values: list, sizes: list[int]):
    if path in ITERATION_RECORDS and all(isinstance(v, list) for v in values):
        return _merge_records(values, sizes, ITERATION_RECORDS[path])
    if path in EPISODE_FIELDS and all(isinstance(v, list) for v in values):
        if [len(v) for v in values] != list(sizes):
            raise MsqlInputError(f"result.json of the pieces: {path} has {[len(v) for v in values]} entries where "
                                 f"the pieces have {list(sizes)} episodes")
        return [x for v in values for x in v]
    if all(isinstance(v, dict) for v in values) and len({tuple(v) for v in values}) == 1:
        return {k: _merge_at(f"{path}.{k}" if path else k, [v[k] for v in values], sizes) for k in values[0]}
    return _per_piece(values)


def merge_result_fields(results: list[dict], sizes: list[int]) -> dict:
    """result.json of a run from those of its pieces (shards, chunks), in global episode order.

    Parameters
    ----------
    results : list of dict
        Each piece's result.json fields, in episode order.
    sizes : list of int
        Each piece's episodes.

    Returns
    -------
    dict
        The fields of the whole run: the per-episode fields (:data:`EPISODE_FIELDS`, and those
        of the per-iteration records) concatenated, ``episodes`` and ``learn_time_s`` summed,
        ``iteration`` the largest, every other field kept where the pieces agree.
    """
    merged = {}
    for key in results[0]:
        values = [r.get(key) for r in results]
        if key == "episodes":
            merged[key] = sum(sizes)
        elif key == "learn_time_s":
            merged[key] = sum(values)         # CPU seconds of learning, all pieces together
        elif key == "iteration":
            merged[key] = max(values)
        else:
            merged[key] = _merge_at(key, values, sizes)
    return merged


# -- the typed view ----------------------------------------------------------------------------
class Truth(NamedTuple):
    """The model-based optimum the learned gain is measured against, per episode.

    Attributes
    ----------
    H : numpy.ndarray
        ``(batch, l, l)``, l = nzp + m: H*.
    K : numpy.ndarray
        ``(batch, m, nzp)``: K*.
    """

    H: np.ndarray             # (batch, l, l), l = nzp + m
    K: np.ndarray             # (batch, m, nzp)


class _Controller(NamedTuple):
    """What the exported controller needs beyond K: the window N, p, q, the period and the
    servo internal model ``(a (batch, d), Cr (batch, p, q))`` or None."""

    window: int
    noutputs: int
    nexo: int
    dt: float | tuple | None          # the plant's sampling period: one, or one per episode
    internal_model: tuple | None


class Result:
    """A learning run's outcome: result.json's fields (:attr:`fields`) with typed views.

    Arrays are numpy, batch first, one entry per episode: :attr:`K` ``(batch, m, nzp)``, :attr:`H`
    ``(batch, l, l)``, :attr:`status` a list of :class:`~torch_msql.learning.status.Status`,
    :attr:`truth` the optimum measured against (or None: no model), :attr:`history` one record
    per iteration. :meth:`controller` gives an episode's learned controller (inputs y and w,
    output u), :meth:`to_json` the fields as written to result.json. Returned by
    :func:`torch_msql.learn`, or read from a run folder by :meth:`load`.

    Parameters
    ----------
    fields : dict
        result.json's fields (NaN and Inf as None).
    controller : _Controller, optional
        The sizes the exported controller needs beyond K (the window N, p, q, the period, the
        servo internal model); None for a loaded run, which reads them from its folder.

    Attributes
    ----------
    fields : dict
        result.json's fields.
    run_dir : Path or None
        The run folder it was loaded from (:meth:`load`, :func:`torch_msql.run_config`; its
        config.yaml is the resolved config); None for :func:`torch_msql.learn`'s.
    """

    def __init__(self, fields: dict, controller: _Controller | None = None):
        self.fields = fields
        self._controller = controller
        self.run_dir = None               # Result.load: the run folder the controller is read from

    @classmethod
    def load(cls, run_dir: str | Path) -> "Result":
        """The result of a finished run folder (its result.json; its controller from config.yaml).

        Parameters
        ----------
        run_dir : str or Path
            The folder of a ``train`` or ``fit`` run.

        Returns
        -------
        Result
            Its fields; :meth:`controller` reads the controller's sizes from the folder.

        Raises
        ------
        MsqlInputError
            The folder holds no result.json.
        """
        run_dir = Path(run_dir)
        path = run_dir / "result.json"
        if not path.is_file():
            raise MsqlInputError(f"{str(run_dir)!r} holds no result.json (give the folder of a train or fit run)")
        fields = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(fields, dict) or fields.get("K") is None:
            chunked = isinstance(fields, dict) and fields.get("tables")
            raise MsqlInputError(f"{str(run_dir)!r}: result.json holds no learned K" + (
                " (a run in chunks keeps it in arrays.npz: load the chunk's folder, shards/rank_R/chunk_J)"
                if chunked else f" (run_state {fields.get('run_state') if isinstance(fields, dict) else None!r})"))
        result = cls(fields)
        result.run_dir = run_dir
        return result

    def __repr__(self) -> str:
        n = self.fields.get("episodes")
        statuses = ", ".join(sorted(set(self.fields.get("status") or [])))
        return f"Result(method={self.fields.get('method')!r}, episodes={n}, status: {statuses})"

    # numpy views of the fields
    @property
    def K(self) -> np.ndarray:
        """The learned gains ``(batch, m, nzp)``: ``u = -K zp`` (NaN where an episode has none)."""
        return _nan_array(self.fields["K"])

    @property
    def H(self) -> np.ndarray:
        """The learned Q-kernels ``(batch, l, l)``."""
        return _nan_array(self.fields["H"])

    @property
    def status(self) -> list[Status]:
        """Each episode's final :class:`Status`."""
        return [Status(s) for s in self.fields["status"]]

    @property
    def messages(self) -> list[str]:
        """Each episode's status message: what was measured and what to change."""
        return [d["message"] for d in self.fields["status_detail"]]

    @property
    def ok(self) -> bool:
        """Every episode ended ``ok`` in a completed run."""
        return self.fields.get("run_state") == "completed" and all(s == Status.OK for s in self.status)

    @property
    def truth(self) -> Truth | None:
        """H*, K* per episode (the plant's model or the validation model), or None without a model."""
        if self.fields.get("K_star") is None:
            return None
        return Truth(_nan_array(self.fields["H_star"]), _nan_array(self.fields["K_star"]))

    @property
    def K_rel_error(self) -> np.ndarray | None:
        """max|K - K*| / max|K*| per episode ``(batch,)`` (relative), or None without a truth."""
        truth = self.truth
        if truth is None:
            return None
        return np.abs(self.K - truth.K).max(axis=(1, 2)) / np.abs(truth.K).max(axis=(1, 2))

    @property
    def excess_cost(self) -> np.ndarray | None:
        """J(K)/J(K*) - 1 per episode ``(batch,)`` (inf: the loop's cost is infinite), or None."""
        excess = self.fields.get("excess_cost")
        return None if excess is None else np.array([math.inf if v is None else v for v in excess])

    @property
    def history(self) -> list[dict]:
        """One record per iteration: ``dH``, ``H_error``, ``K_error``, ``excess_cost``, ``rank``, ``cond``."""
        return self.fields["history"]

    def to_json(self) -> dict:
        """The fields as result.json holds them (a copy: NaN and Inf are null).

        Returns
        -------
        dict
            A deep copy of :attr:`fields`.
        """
        return copy.deepcopy(self.fields)

    def controller_matrices(self, episode: int = 0) -> ControllerMatrices:
        """Episode ``episode``'s learned controller as numpy matrices (no python-control needed).

        ``s[k+1] = A s + B [y; w]``, ``u = C s + D [y; w]``.

        Parameters
        ----------
        episode : int
            The episode's index (negative counts from the end).

        Returns
        -------
        ControllerMatrices
            ``A``, ``B``, ``C``, ``D`` and the signal names (``inputs``, ``outputs``, ``states``).

        Raises
        ------
        MsqlInputError
            ``episode`` out of range, or its K holds NaN or Inf (a loaded run: the
            :class:`~torch_msql.errors.ConfigError` of its folder's reading).
        """
        K, c = self._gain(episode)
        return controller_matrices(K, c.window, c.noutputs, c.nexo, internal_model=c.internal_model)

    def controller(self, episode: int = 0, dt: float | None = None):
        """Episode ``episode``'s learned controller as a discrete ``control.StateSpace``.

        Inputs ``y[i]``, ``w[i]``; output ``u[i]``; state the window. Needs python-control
        (``pip install -e ".[control]"``).

        Parameters
        ----------
        episode : int
            The episode's index (negative counts from the end).
        dt : float, optional
            Its sampling period (default the run's, if known; else ``True``, unspecified).

        Returns
        -------
        control.StateSpace
            The controller: p + q inputs, m outputs.

        Raises
        ------
        MsqlInputError
            python-control is not installed, ``episode`` is out of range, or its K holds NaN or Inf
            (a loaded run: the :class:`~torch_msql.errors.ConfigError` of its folder's reading).
        """
        K, c = self._gain(episode)
        return controller_to_control(K, c.window, c.noutputs, c.nexo, dt=dt if dt is not None else c.dt,
                                     internal_model=c.internal_model)

    def _gain(self, episode: int) -> tuple[torch.Tensor, _Controller]:
        if self._controller is None:            # a loaded run: the export's reading of its folder
            if self.run_dir is None:
                raise MsqlInputError("controller: this Result has neither its problem (tm.learn gives it) nor a run "
                                     "folder (tm.Result.load(run_dir)); the window and sizes are unknown")
            from .export import load_run_controller
            rc = load_run_controller(self.run_dir, episode)
            return rc.K, _Controller(rc.window, rc.noutputs, rc.nexo, rc.dt, rc.internal_model)
        K = torch.as_tensor(self.K)
        batch = K.shape[0]
        if not -batch <= episode < batch:
            raise MsqlInputError(f"episode: {episode} is out of range; the result has {batch} episode(s)")
        episode %= batch
        if not bool(torch.isfinite(K[episode]).all()):
            raise MsqlInputError(f"episode {episode}'s K holds NaN or Inf (status {self.fields['status'][episode]}); "
                                 "there is no controller to give")
        c = self._controller
        im = None
        if c.internal_model is not None:
            a, Cr = c.internal_model
            im = (a[episode % a.shape[0]], Cr[episode % Cr.shape[0]])
        dt = c.dt[episode] if isinstance(c.dt, tuple) else c.dt
        return K[episode], c._replace(internal_model=im, dt=dt)


def _nan_array(value) -> np.ndarray:
    """A JSON array with null for NaN (as result.json writes it) as a float array."""
    return np.array(value, dtype=np.float64)      # numpy reads None as NaN in a float array


def controller_sizes(problem) -> _Controller:
    """The controller's sizes for a problem's learned gain (:class:`Result`'s ``controller``)."""
    dt = getattr(problem.plant, "sampling_period", None)         # None: the plant has none
    if problem.servo is not None:
        im = (problem.servo.model.a.detach().cpu().numpy(),
              problem.servo.exo.Cr.expand(problem.batch, -1, -1).detach().cpu().numpy())
        return _Controller(problem.window, problem.servo.exo.Cr.shape[-2], problem.servo.exo.Cr.shape[-1], dt, im)
    return _Controller(problem.window, problem.plant.noutputs, problem.exo.F.shape[-1], dt, None)
