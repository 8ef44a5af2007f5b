"""Command line: learn a tracking controller from a YAML config.

    torch-msql train --config configs/paper.yaml [--run-dir DIR] [--set learner.beta=0 ...]
    torch-msql resume DIR
    python -m torch_msql.train ...        the same as torch-msql train

Reads and checks the config (exit 2 with one message if anything is wrong, nothing written),
computes the model-based optimum H*, K* to measure against, runs the learner (batched over
episodes), logs each iteration to TensorBoard, evaluates the learned gain in a noise-free
rollout and writes ``config.yaml`` and ``result.json`` into a fresh run folder.

No run is lost: after every iteration ``checkpoint.pt`` is written (atomically); on SIGINT or
SIGTERM the run stops after the iteration in progress, ``result.json`` says ``"run_state":
"interrupted"`` with that iteration's H and K, and ``--resume DIR`` continues it to the same
result as an uninterrupted run. A signal before the run folder exists leaves nothing behind.
Exit status (:mod:`.exits`): 0 done, 1 internal error (traceback with --debug), 2 bad input
(one line), 130 / 143 interrupted by SIGINT / SIGTERM.
"""

from __future__ import annotations

import functools
import json
import math
import os
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

from .build import build_ground_truth, build_learner, build_problem, resolve_device
from .checkpoint import (CHECKPOINT, GracefulStop, config_fingerprint, load_checkpoint, restore,
                         save_checkpoint, snapshot)
from .exits import INTERRUPTS, Interrupted, command_parser, config_from_args, run_main, signal_name
from .config import load_config
from .episodes import select_episodes
from .limits import check_data_size
from ..errors import ConfigError, MsqlInputError
from ..threads import set_threads
from ..formatting import JsonRecord, json_floats as _floats, yaml_text
from ..system.evaluation import closed_loop_radius, evaluation_rms
from ..system.tracking import tracking_ratio
from .tracking_plot import write_tracking_figure
from ..system.protocol import is_black_box, model_problem
from ..system.validation import check_fields, recording
from ..system.fused import subproblem
from ..system.policy_cost import CostReport, LoopMaps, cost_report, initial_moment, loop_maps, policy_cost
from .rundir import atomic_write_json, atomic_write_text, claim_run_dir, discard_run_dir, new_run_dir
from ..learning.base import max_abs, max_abs_error as _max_abs
from ..learning.status import evaluation_limits, flag_unstable_evaluation
from .summary import format_summary

__all__ = ["main", "run_experiment", "RunInterrupted"]

# result.json fields that measure time; everything else is bit-identical for the same config
TIMING_FIELDS = ("learn_time_s", "wall_time_s")


class RunInterrupted(Interrupted):
    """A signal stopped the run; its folder holds the last completed iteration (resumable)."""

    def __init__(self, signal_name: str, run_dir: Path, iteration: int):
        super().__init__(signal_name, f"interrupted by {signal_name} after iteration {iteration}; "
                         f"{run_dir} holds its H and K; continue with: torch-msql resume {run_dir} "
                         f"(or python -m torch_msql.train --resume {run_dir})")
        self.run_dir, self.iteration = Path(run_dir), iteration


class _Logger:
    """TensorBoard scalars grouped by phase (convergence/, error/, cost/, data/, schedule/, eval/)."""

    def __init__(self, run_dir: Path, enabled: bool, config: dict, learner, truth=None):
        self.writer = None
        self.has_kernel, self.schedule_tag = learner.has_kernel, learner.schedule_tag
        # max|K*| per episode, for error/K_rel (the summary's max|K - K*| / max|K*|); None: no truth
        self.K_scale = None if truth is None else _floats(max_abs(truth.K))
        if enabled:
            # imported here: TensorBoard's protobufs are 0.13 s of start-up (python -X importtime)
            from torch.utils.tensorboard import SummaryWriter
            self.writer = SummaryWriter(log_dir=str(run_dir))
            self.writer.add_text("config", "```yaml\n" + yaml_text(config) + "\n```")

    def iteration(self, j: int, record: dict):
        if self.writer is None:
            return
        w = self.writer
        pairs = (("dH", "convergence/dH"), ("H_error", "error/H")) if self.has_kernel else ()
        for key, tag in (*pairs, ("K_error", "error/K")):
            if record[key] is None:            # no truth (a plant without a model)
                continue
            values = torch.tensor([v for v in record[key] if v is not None] or [math.nan])
            w.add_scalar(f"{tag}_max", values.max().item(), j)
            w.add_scalar(f"{tag}_median", values.median().item(), j)
        rel = relative_errors(record["K_error"], self.K_scale)
        if rel is not None:              # error/K_* are absolute, max|K - K*|; these relative to max|K*|
            values = torch.tensor([v for v in rel if v is not None] or [math.nan])
            w.add_scalar("error/K_rel_max", values.max().item(), j)
            w.add_scalar("error/K_rel_median", values.median().item(), j)
        if record.get("excess_cost") is not None:     # null: infinite cost
            excess = torch.tensor([math.inf if v is None else v for v in record["excess_cost"]])
            w.add_scalar("cost/excess_max", excess.max().item(), j)
            w.add_scalar("cost/excess_median", excess.median().item(), j)
            w.add_scalar("cost/stable_fraction", sum(record["closed_loop_stable"]) / len(excess), j)
        w.add_scalar(self.schedule_tag, record["N_j"], j)
        if "phase" in record:     # hybrid: fraction of the active episodes that took a PI step
            taken = [p == "policy_iteration" for p in record["phase"] if p is not None]
            w.add_scalar("schedule/phase", sum(taken) / max(len(taken), 1), j)
        w.add_scalar("data/rank_min", min(record["rank"]), j)
        conds = [c for c in record["cond"] if c is not None and c > 0]   # 0: a solve of NaN rows
        w.add_scalar("data/log10_cond_max", math.log10(max(conds)) if conds else math.inf, j)

    def close(self, result: dict | None):
        """Flush and close; ``result``: its eval/ scalars first (None: none, the run is discarded)."""
        if self.writer is None:
            return
        if result is None:
            self.writer.close()
            return
        for key in ("tracking_rms", "tracking_rms_star") if result.get("evaluation") else ():
            values = [v for v in result["evaluation"][key] or [] if v is not None]
            if values:
                self.writer.add_scalar(f"eval/{key}_max", max(values), 0)
        if result.get("excess_cost") is not None:
            excess = [math.inf if v is None else v for v in result["excess_cost"]]
            self.writer.add_scalar("eval/excess_cost_max", max(excess), 0)
        for key in ("ratio", "ratio_star") if result.get("tracking") else ():
            values = [math.inf if v is None else v for v in result["tracking"][key] or []]
            if values:
                self.writer.add_scalar(f"eval/tracking_{key}_max", max(values), 0)
        self.writer.flush()
        self.writer.close()


def _progress(config: dict, total: int):
    mode = config["logging"]["progress"]
    show = mode == "always" or (mode == "auto" and sys.stderr.isatty() and total > 20)
    if not show:
        return None
    return tqdm(total=total, desc="iterations", unit="it", leave=False)


def relative_errors(errors, scales):
    """``errors[b] / scales[b]`` per episode (None where either is None), or None without both."""
    if errors is None or scales is None:
        return None
    return [None if e is None or s is None or s == 0 else e / s for e, s in zip(errors, scales)]


def truth_error(learned: torch.Tensor, truth, name: str):
    """max|learned - truth.<name>| per episode as JSON floats; None without a truth (no model)."""
    return None if truth is None else _floats(_max_abs(learned, getattr(truth, name)))


def truth_part(truth, name: str):
    """``truth.<name>`` as JSON floats, or None when there is no truth."""
    return None if truth is None else _floats(getattr(truth, name))


# The initial-state distribution of the excess cost (system/policy_cost.py), as result.json states it.
COST_INITIAL_STATE = ("consistent windows: x ~ N(0, a^2 I), w ~ N(0, a^2 I), the N inputs filling the window "
                      "~ N(0, a^2 I), a = |w0| (the reference amplitude)")


def cost_fields(problem, K, truth, full: bool = True) -> dict:
    """The excess discounted cost J(K)/J(K*) - 1 (null: infinite, sqrt(gamma) rho >= 1) and the
    closed-loop stability (spectral radius below 1) per episode, exact from the model; ``full``:
    also J(K), J(K*) and the initial-state distribution (result.json). None without a truth."""
    model = model_problem(problem)              # the plant's own model, or validation's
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


def _record(info, learner, truth, cost: IterationCost | None = None) -> dict:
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


def _result(config, problem, truth, learner, history, run_state: str, learn_time: float,
            evaluate: bool, cost: IterationCost | None = None) -> dict:
    """The content of result.json; ``evaluate``: run the noise-free evaluation rollouts;
    ``cost``: the run's :class:`IterationCost` (None: the cost fields computed afresh)."""
    ev = config["evaluation"]
    details = learner.status_details()
    evaluation = None
    # the closed-loop radius needs a model: the plant's own, or validation's (else None)
    model = model_problem(problem)
    learned = cost.radius(learner.K) if cost is not None else None
    if model is not None and learned is None:
        learned = closed_loop_radius(model, learner.K)
    radius = _floats(learned) if model is not None else None
    star = None
    if truth is not None:
        star = cost.radius_star if cost is not None and cost.model is not None else closed_loop_radius(model, truth.K)
    radius_star = _floats(star) if star is not None else None
    if evaluate:
        # on the plant itself (a plant without a model: from its reset(), as it is, nonlinear too);
        # a linear plant's in closed form (system/evaluation.evaluation_rms)
        rms = _floats(evaluation_rms(problem, learner.K, ev["steps"], ev["tail"]))
        rms_star = _floats(evaluation_rms(problem, truth.K, ev["steps"], ev["tail"])) if truth is not None else None
        evaluation = {"steps": ev["steps"], "tail": ev["tail"], "tracking_rms": rms,
                      "tracking_rms_star": rms_star}
        # a learned gain that blows up the rollout or the loop is never ok, whichever learner
        # learned it; where K* blows it up too, the plant is to blame, not the learner
        details = flag_unstable_evaluation(
            details, rms, evaluation_limits(learner, problem), tracking_rms_star=rms_star,
            radius=radius, radius_star=radius_star)
    monitor = learner.monitor
    H_det = monitor.determined_error(learner.H, truth.H) if monitor is not None and truth is not None else None
    tracking = tracking_fields(model, learner.K, truth)
    result = {
        "name": config["name"],
        "method": config["learner"]["method"],
        "schedule": config["learner"]["exploration"]["schedule"],
        "run_state": run_state,
        "episodes": problem.batch,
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
        "truth": truth_source(config, truth),
        "history": history,
        "evaluation": evaluation,
        "formulation": config["cost"].get("formulation", "lqt"),
        "tracking": tracking,
        "internal_model": internal_model_fields(problem),
        "learn_time_s": learn_time,
    }
    result.update(learner.result_extras())
    return result


def tracking_fields(model, K: torch.Tensor, truth) -> dict | None:
    """How well K and K* track (:func:`~torch_msql.system.tracking.tracking_ratio`): the steady-state
    RMS(e)/RMS(r) of each on the model (None without one)."""
    if model is None:
        return None
    star = _floats(tracking_ratio(model, truth.K)) if truth is not None else None
    return {"ratio": _floats(tracking_ratio(model, K)), "ratio_star": star}


def internal_model_fields(problem) -> dict | None:
    """The servo controller's internal model for the export: phi's ``a`` and ``Cr`` per episode."""
    if problem.servo is None:
        return None
    return {"a": _floats(problem.servo.model.a), "Cr": _floats(problem.servo.exo.Cr.expand(problem.batch, -1, -1))}


def truth_source(config: dict, truth) -> str | None:
    """Where H*, K* come from: "plant" (its model), "validation" (validation.kind), or None."""
    if truth is None:
        return None
    return "validation" if config.get("validation", {}).get("kind", "none") != "none" else "plant"


def _open_run(config: dict, run_dir, root, resume: bool, fingerprint: str, learner, problem):
    """The run folder, its history and time so far, and the checkpoint to fall back on.

    A new run gets ``config.yaml`` and the iteration-0 checkpoint together: if either cannot be
    written (or a second signal comes in between), what was made is removed again.
    """
    if resume:
        run_dir = Path(run_dir)
        snap = load_checkpoint(run_dir, config)
        history, elapsed = restore(snap, learner, problem)
        return run_dir, snap, history, elapsed
    existed = run_dir is not None and Path(run_dir).is_dir()
    run_dir = claim_run_dir(run_dir) if run_dir is not None else new_run_dir(config["name"], root)
    try:
        atomic_write_text(run_dir / "config.yaml", yaml_text(config))
        snap = snapshot(fingerprint, learner, problem, [], 0.0)   # resumable from the start
        save_checkpoint(run_dir, snap)
    except BaseException:
        discard_run_dir(run_dir, keep_folder=existed)
        raise
    return run_dir, snap, [], 0.0


def run_experiment(config: dict, run_dir: str | Path | None = None, *, root: str | Path = "runs",
                   echo: bool = True, resume: bool = False, on_iteration=None,
                   episodes: tuple[int, int] | None = None) -> dict:
    """Run one resolved config end to end; returns the result dict written to result.json.

    ``resume``: ``run_dir`` is an interrupted run of this config; go on from its checkpoint.
    ``episodes``: ``(start, stop)``, run only those episodes of the config's batch (a shard or
    chunk, :mod:`.sharded`; their global indices key the random draws).
    ``on_iteration(learner, record)`` is called after each completed (and checkpointed)
    iteration. A signal before the run folder exists raises :class:`~.exits.Interrupted`
    (nothing written); once it exists, :class:`RunInterrupted` (the folder is resumable).
    """
    try:                                      # nothing is written before the run folder opens
        torch.manual_seed(config["seed"])
        set_threads(config.get("threads", 0))
        device = resolve_device(config["device"])
        problem = build_problem(config, device)
        if resume and is_black_box(problem.plant):
            raise ConfigError(f"resume: a plant of kind {config['plant']['kind']} keeps its state to itself, "
                              f"so {run_dir} cannot go on where it stopped; start a new run")
        if episodes is not None:
            problem = select_episodes(problem, *episodes)
        check_data_size(config, problem)
        truth = build_ground_truth(problem)
        learner = build_learner(config, problem)
    except INTERRUPTS as exc:
        what = f"{run_dir} is unchanged" if resume else "nothing was written"
        raise Interrupted(signal_name(exc), f"interrupted by {signal_name(exc)} before the run "
                          f"started; {what}") from None
    fingerprint = config_fingerprint(config)
    existed = run_dir is not None and Path(run_dir).is_dir()
    stop = GracefulStop(echo=echo)            # from here a first signal asks to stop in order
    with stop:
        try:
            run_dir, snap, history, elapsed = _open_run(config, run_dir, root, resume, fingerprint,
                                                        learner, problem)
            # a run refused while it runs (bad input: exit 2) leaves nothing; a resumed one its folder
            discard = None if resume else functools.partial(discard_run_dir, run_dir, keep_folder=existed)
        except INTERRUPTS as exc:      # a second signal while opening: nothing was kept
            raise Interrupted(signal_name(exc), f"interrupted by {signal_name(exc)} before the run "
                              "started; nothing was written") from None
        try:
            return _iterate(config, run_dir, problem, truth, learner, snap, history, elapsed, stop,
                            fingerprint, echo, on_iteration, discard)
        except INTERRUPTS as exc:      # a further signal while wrapping up: the checkpoint holds
            raise RunInterrupted(stop.requested or signal_name(exc), run_dir,
                                 int(load_checkpoint(run_dir, config)["iteration"])) from None


def _iterate(config, run_dir, problem, truth, learner, snap, history, elapsed, stop, fingerprint,
             echo, on_iteration, discard=None) -> dict:
    """The iterations, each checkpointed, then result.json (under ``stop``'s signal handlers).
    ``discard()``: remove the run folder, for bad input found while running (None: keep it)."""
    logger = _Logger(run_dir, config["logging"]["tensorboard"], config, learner, truth)
    learner.attach_run_dir(run_dir, config["logging"]["tensorboard"])   # the critic's own logger

    start = time.perf_counter()
    wall = lambda: time.perf_counter() - start  # noqa: E731
    bar = _progress(config, learner.settings.max_iterations)
    cost = IterationCost(problem, truth)
    try:
        with recording(problem) as recorder:   # the validation model's check, on the plant's data
            while not learner.done and stop.requested is None:
                info = learner.step()
                record = _record(info, learner, truth, cost)
                history.append(record)
                snap = snapshot(fingerprint, learner, problem, history, elapsed + wall())
                save_checkpoint(run_dir, snap)
                logger.iteration(info.iteration, record)
                if bar is not None:
                    bar.update(1)
                if on_iteration is not None:
                    on_iteration(learner, record)
    except INTERRUPTS as exc:          # a second signal, inside an iteration
        stop.requested = stop.requested or signal_name(exc)
        history, _ = restore(snap, learner, problem)        # back to the last completed one
        save_checkpoint(run_dir, snap)
    except MsqlInputError:                    # bad input (a plant that ends its episode): exit 2
        if discard is None:
            raise
        logger.close(None)
        discard()
        raise
    except Exception as exc:                  # an internal error: keep what was completed
        history, _ = restore(snap, learner, problem)
        result = _result(config, problem, truth, learner, history, "failed", snap["elapsed"], False, cost)
        result["error"] = f"{type(exc).__name__}: {exc}"
        atomic_write_json(run_dir / "result.json", result, compact=True)
        raise
    finally:
        if bar is not None:
            bar.close()
    learn_time = elapsed + wall()

    if stop.requested is not None:
        result = _result(config, problem, truth, learner, history, "interrupted", snap["elapsed"], False, cost)
        result["interrupted_by"] = stop.requested
        result["wall_time_s"] = wall()
        atomic_write_json(run_dir / "result.json", result, compact=True)
        logger.close(result)
        raise RunInterrupted(stop.requested, run_dir, learner.iteration)
    result = _result(config, problem, truth, learner, history, "completed", learn_time, True, cost)
    result.update(check_fields(problem, recorder))
    result["wall_time_s"] = wall()
    atomic_write_json(run_dir / "result.json", result, compact=True)
    logger.close(result)
    if config["logging"].get("figures", True):
        section = config["validation"] if is_black_box(problem.plant) else config["plant"]
        write_tracking_figure(run_dir, config, model_problem(problem), learner.K,
                              truth.K if truth is not None else None, config["logging"]["tensorboard"],
                              section.get("kind"))
    if echo:
        print(format_summary(result, run_dir))
    return result


def _resume_config(run_dir: str) -> dict:
    """The resolved config of an interrupted run folder (checked again)."""
    path = Path(run_dir)
    if not path.is_dir():
        raise ConfigError(f"--resume: {run_dir!r} is not a folder")
    if not (path / "config.yaml").is_file():
        raise ConfigError(f"--resume: {run_dir!r} holds no config.yaml, so it is not a run folder")
    result = path / "result.json"
    if result.is_file():
        try:
            state = json.loads(result.read_text()).get("run_state")
        except (ValueError, AttributeError):
            state = None
        if state == "completed":
            raise ConfigError(f"--resume: {run_dir!r} is complete (result.json says completed); "
                              "nothing to resume")
    if not (path / CHECKPOINT).is_file():     # every run writes it with config.yaml: it was removed
        raise ConfigError(f"--resume: {run_dir!r} holds no {CHECKPOINT}, so there is nothing to go on "
                          f"from; start a new run with --config {path / 'config.yaml'}")
    if not os.access(path, os.W_OK | os.X_OK):
        raise ConfigError(f"--resume: {run_dir!r} is not writable, so the run cannot go on there")
    return load_config(path / "config.yaml")


def _parser():
    p = command_parser("torch-msql train", __doc__.split("\n\n")[0])
    p.add_argument("--resume", metavar="DIR", default=None, help="continue an interrupted run in DIR "
                   "(torch-msql resume DIR)")
    from .sharded import add_scale_out_options
    add_scale_out_options(p)
    return p


def _train(args) -> int:
    from . import sharded
    if args.resume is None:
        if args.config is None:
            raise ConfigError("--config FILE (or --resume DIR) is required")
        config = config_from_args(args)
        scale = sharded.scale_out_from_args(args, config)
        if scale.active:
            sharded.run_sharded(config, args.out, scale=scale)
        else:
            run_experiment(config, args.out)
        return 0
    for given, option in ((args.config, "--config"), (args.out, "--run-dir/--out"),
                          (args.overrides, "--set"), (args.chunk_size, "--chunk-size")):
        if given:
            raise ConfigError(f"{option} cannot be used with --resume: the run goes on with the "
                              "config and folder it started with")
    if Path(args.resume).is_dir() and sharded.is_sharded(args.resume):
        sharded.resume_sharded(args.resume, load_config(Path(args.resume) / "config.yaml"), args)
    else:
        run_experiment(_resume_config(args.resume), args.resume, resume=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``torch-msql train`` / ``python -m torch_msql.train``; the exit status (see the module doc)."""
    return run_main(_train, _parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
