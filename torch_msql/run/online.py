"""The load step: a controller that runs continuously, notices a plant change and re-learns.

    torch-msql online --config configs/online.yaml [--run-dir DIR] [--set online.step_at=2000 ...]

One physical trajectory (the ``bursts`` schedule; window_start's side rollouts need a resettable
plant). The run alternates two modes:

  * learn: the learner's iterations (probing in bursts) until it converges;
  * run: the learned policy ``u = -K zp`` alone, no probing, watched by a detector.

At sample ``online.step_at`` the plant changes (``online.plant_after``, e.g. ``{Ro: 40.0}``: the
paper's load step 50 -> 40 ohm); the state x carries over. Nothing tells the controller. The
detector uses only measured data: the Bellman residual of the running policy under its own
learned kernel, ``res[k] = z[k]'H z[k] - U[k] - gamma z[k+1]'H z[k+1]`` (``z[k+1]`` with the
policy's next action). On the plant H was learned on it is zero up to the learning error; on
another plant it is not. The statistic is ``sum |res| / sum z'Hz`` over the last
``online.window`` samples; above ``online.threshold`` the learner re-learns from the current H
and K (value iteration needs no model and no stabilizing start, and its iteration count starts
afresh), then the policy runs again. A learning phase that does not converge (the guard
tripped, or ``learner.max_iterations``) leaves its last (safe) gain running and disarms the
detector for that episode (``detector_armed`` in result.json). If the plant changes while the
controller is learning, that iteration mixes data of both plants. Writes ``config.yaml``,
``result.json`` (events, times, gain errors against K* of the plant before and after),
``online.png`` and TensorBoard events (and the excess cost J(K)/J(K*) - 1 of the gain on
the plant after the step, per learning iteration and at the end) (scalars by phase, see :func:`_scalars`).
"""

from __future__ import annotations

import copy
import math
import sys
import time
from pathlib import Path

import torch
from torch.utils.tensorboard import SummaryWriter

from .build import build_learner, build_probing, build_problem
from .plant_kinds import black_box_kinds, config_period
from .config import resolve_config
from .result import cost_fields, result_fields
from .exits import INTERRUPTS, Interrupted, command_parser, config_from_args, run_main, signal_name
from .limits import check_data_size
from ..errors import ConfigError
from ..learning.base import max_abs_error as _max_abs
from ..learning.features import quadratic_form
from ..system.load_step import LoadStep
from .tracking_plot import write_tracking_figure
from .rundir import atomic_write_json, atomic_write_text, claim_run_dir, discard_run_dir, new_run_dir
from ..formatting import json_floats as _floats, yaml_text   # shape-preserving: K stays (batch, m, nzp)
from ..system.trace import Trace

__all__ = ["run_online", "main", "after_config", "LoadStep"]


def after_config(config: dict) -> dict:
    """The resolved config of the plant after the step (``online.plant_after`` merged in)."""
    change = config["online"]["plant_after"]
    if change is None:
        raise ConfigError("online.plant_after: required by the online mode: the plant keys that change "
                          "at the step, e.g. {Ro: 40.0}")
    raw = copy.deepcopy(config)
    raw["plant"] = {**raw["plant"], **change}
    try:
        return resolve_config(raw)
    except ConfigError as exc:
        raise ConfigError(f"online.plant_after: {exc}") from None


class _Detector:
    """Running ``sum |res| / sum z'Hz`` over the last ``window`` samples, per episode."""

    def __init__(self, batch: int, window: int):
        self.window = window
        self.res = torch.zeros(batch, window, dtype=torch.float64)
        self.size = torch.zeros(batch, window, dtype=torch.float64)
        self.count = 0

    def reset(self):
        self.res.zero_(), self.size.zero_()
        self.count = 0

    def push(self, res: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
        i = self.count % self.window
        self.res[:, i], self.size[:, i] = res.abs().cpu().double(), size.abs().cpu().double()
        self.count += 1
        stat = self.res.sum(-1) / self.size.sum(-1).clamp_min(torch.finfo(torch.float64).tiny)
        full = self.count >= self.window
        return stat if full else torch.zeros_like(stat)


def _check(config: dict) -> None:
    oc, lc = config["online"], config["learner"]
    if config["plant"]["kind"] in black_box_kinds():
        raise ConfigError(f"plant.kind: the online mode changes a plant given by its parameters "
                          f"(online.plant_after); a {config['plant']['kind']} plant has none to change")
    if lc["exploration"]["schedule"] != "bursts":
        raise ConfigError("learner.exploration.schedule: the online mode runs one physical trajectory, "
                          f"so it needs bursts (got {lc['exploration']['schedule']!r}; window_start's "
                          "side rollouts need a plant that can be reset)")
    if lc["method"] != "value_iteration":
        raise ConfigError("learner.method: the online mode re-learns by value_iteration (it needs no "
                          f"stabilizing start on the changed plant); got {lc['method']!r}")
    if oc["step_at"] >= oc["steps"]:
        raise ConfigError(f"online.step_at: {oc['step_at']} is not before the end of the run "
                          f"(online.steps {oc['steps']})")




def run_online(config: dict, run_dir: str | Path | None = None, *, root: str | Path = "runs",
               echo: bool = True) -> dict:
    """Run the online mode of a resolved config; returns the result written to result.json
    (plus the ``trace`` tensors and per-step records under ``_series``, not written)."""
    _check(config)
    try:                                      # nothing is written before the run folder opens
        torch.manual_seed(config["seed"])
        cfg_after = after_config(config)
        before, after = build_problem(config), build_problem(cfg_after)
        if (before.batch, before.nz) != (after.batch, after.nz):
            raise ConfigError("online.plant_after: the plant after the step must have the same sizes "
                              "and episodes as before")
        check_data_size(config, before)
        truth_before, truth_after = before.ground_truth(), after.ground_truth()
    except INTERRUPTS as exc:
        raise Interrupted(signal_name(exc), f"interrupted by {signal_name(exc)} before the run "
                          "started; nothing was written") from None
    existed = run_dir is not None and Path(run_dir).is_dir()
    run_dir = claim_run_dir(run_dir) if run_dir is not None else new_run_dir(config["name"], root)
    try:
        atomic_write_text(run_dir / "config.yaml", yaml_text(config))
        return _run(config, run_dir, before, after, truth_before, truth_after, echo)
    except INTERRUPTS as exc:          # one trajectory, not resumable: leave no half run behind
        discard_run_dir(run_dir, keep_folder=existed)
        raise Interrupted(signal_name(exc), f"interrupted by {signal_name(exc)}; an online run cannot "
                          f"be resumed, so {run_dir} was removed again; run it again") from None


def _run(config, run_dir, before, after, truth_before, truth_after, echo) -> dict:
    oc = config["online"]
    start = time.perf_counter()
    world = LoadStep(before, after, oc["step_at"])
    trace = Trace(before)
    events, phases, history = [], [], []   # phases: (mode, first sample, last sample + 1)
    series = {"stat": [], "K_err_before": [], "K_err_after": []}    # one entry per sample
    with world, trace:
        learner = build_learner(config, before, probing=trace.tap(build_probing(config, before)))
        detector = _Detector(before.batch, oc["window"])
        mode, mode_start, relearn_count = "learn", 0, 0
        learning = 0.0                                          # seconds in the learning phases' steps
        armed = torch.ones(before.batch, dtype=torch.bool)      # the detector watches these
        H, K = learner.H, learner.K

        def note(kind, **extra):
            events.append({"event": kind, "sample": learner.k, **extra})

        def record(K_ran, stat, upto):
            """Per sample up to ``upto``: detector statistic, errors of the gain that ran."""
            errs = _max_abs(K_ran, truth_before.K).cpu(), _max_abs(K_ran, truth_after.K).cpu()
            while len(series["stat"]) < upto:
                series["stat"].append(stat)
                series["K_err_before"].append(errs[0]), series["K_err_after"].append(errs[1])

        nan = torch.full((before.batch,), math.nan, dtype=torch.float64)
        while learner.k < oc["steps"]:
            if mode == "learn":
                K_ran = learner.K.clone()
                began = time.perf_counter()
                info = learner.step()
                learning += time.perf_counter() - began
                record(K_ran, nan, len(trace))
                history.append({"sample": learner.k, "iteration": info.iteration, "N_j": info.N_j,
                                "dH": _floats(info.dH),
                                "K_error_before": _floats(_max_abs(learner.K, truth_before.K)),
                                "K_error_after": _floats(_max_abs(learner.K, truth_after.K)),
                                "excess_cost_after": _excess(after, learner.K, truth_after)})
                if learner.done:
                    phases.append(("learn", mode_start, learner.k))
                    ok = bool(learner.converged.all())
                    armed &= learner.converged.cpu()     # a failed phase: keep its gain, stop watching
                    note("learned" if ok else "learning_stopped", iterations=info.iteration,
                         status=learner.status(), K_error_before=_floats(_max_abs(learner.K, truth_before.K)),
                         K_error_after=_floats(_max_abs(learner.K, truth_after.K)))
                    mode, mode_start = "run", learner.k
                    H, K = learner.H.clone(), learner.K.clone()
                    detector.reset()
                continue
            # run: one step of the policy without probing (measured: the plant noise stays), and its Bellman residual
            state, u, nxt, U = learner.advance(K)
            zp = before.zp(state)
            z, z1 = torch.cat([zp, u], -1), torch.cat([before.zp(nxt), before.policy(K, nxt)], -1)
            q, q1 = quadratic_form(H, z.unsqueeze(1))[:, 0], quadratic_form(H, z1.unsqueeze(1))[:, 0]
            stat = detector.push(q - U - before.gamma * q1, q)
            record(K, stat, len(trace))
            fired = (stat > oc["threshold"]) & armed
            if bool(fired.any()):
                phases.append(("run", mode_start, learner.k))
                note("detected", statistic=_floats(stat), episodes=torch.nonzero(fired).flatten().tolist())
                learner.relearn(fired)                # a new learning phase: N_j starts afresh
                mode, mode_start, relearn_count = "learn", learner.k, relearn_count + 1
        phases.append((mode, mode_start, learner.k))
    wall = time.perf_counter() - start

    T = config_period(config)                        # the plant kind's period, else the sinusoid's
    at = oc["step_at"]
    detected = [e for e in events if e["event"] == "detected" and e["sample"] >= at]
    false_alarms = [e for e in events if e["event"] == "detected" and e["sample"] < at]
    relearned = [e for e in events if e["event"] in ("learned", "learning_stopped") and e["sample"] > at]
    recover = relearned[0]["sample"] if relearned and detected else None
    # the one builder's fields, judged on the plant after the step (result.Result reads them), then
    # what is online's own: the events, the phases, the detection and both optima
    result = result_fields(config, after, truth_after, learner, history, "completed", learning, evaluate=False,
                           source="plant")
    result.update({
        "plant_after": oc["plant_after"], "step_at": at, "steps": oc["steps"],
        "sampling_period_s": T, "threshold": oc["threshold"], "detector_window": oc["window"],
        "events": events, "phases": [list(p) for p in phases],
        "false_alarms": len(false_alarms),
        "detected_at": detected[0]["sample"] if detected else None,
        "recovered_at": recover,
        "detection_delay_samples": detected[0]["sample"] - at if detected else None,
        "recovery_samples": recover - at if recover is not None else None,
        "recovery_s": (recover - at) * T if recover is not None and T else None,
        "K_star_before": _floats(truth_before.K), "K_star_after": _floats(truth_after.K),
        "K_error_after": _floats(_max_abs(learner.K, truth_after.K)),
        "H_error_after": _floats(_max_abs(learner.H, truth_after.H)),
        # what the final gain costs on the plant after the step (null: infinite), its stability and
        # tracking there: the builder's fields, computed on that plant (which has a model: see above)
        "excess_cost_after": result["excess_cost"], "closed_loop_stable_after": result["closed_loop_stable"],
        "detector_armed": armed.tolist(),
        "tracking_after": result["tracking"],
        "wall_time_s": wall,
    })
    atomic_write_json(run_dir / "result.json", result)
    arrays = trace.arrays()
    T_run = arrays["e"].shape[1]
    result["_series"] = {**arrays, **{k: torch.stack(v[:T_run], 1) for k, v in series.items()}}
    _figure(result, run_dir, config)
    if config["logging"].get("figures", True):       # the final gain on the plant after the step
        write_tracking_figure(run_dir, config, after, learner.K, truth_after.K, config["logging"]["tensorboard"],
                              config["plant"]["kind"])
    if config["logging"]["tensorboard"]:
        _scalars(run_dir, history, result["_series"], result["phases"])
    if echo:
        print(format_online(result, run_dir))
    return result


def _excess(problem, K, truth) -> list:
    """J(K)/J(K*) - 1 of ``K`` on ``problem`` (null: infinite), per episode."""
    return cost_fields(problem, K, truth, full=False)["excess_cost"]


def _scalars(run_dir: Path, history: list, series: dict, phases: list) -> None:
    """TensorBoard scalars against the sample index, grouped by phase: ``learn/`` per iteration
    (dH, K errors against both optima, the excess cost on the plant after the step, N_j), ``run/``
    per sample of the running policy (the detector statistic), ``error/`` per sample (the gain that
    ran against K* before and after); each the max over episodes."""
    def worst(values):
        finite = [v for v in values if v is not None]
        return max(finite) if finite else math.nan

    with SummaryWriter(log_dir=str(run_dir)) as w:
        for h in history:
            w.add_scalar("learn/dH_max", worst(h["dH"]), h["sample"])
            w.add_scalar("learn/K_error_before_max", worst(h["K_error_before"]), h["sample"])
            w.add_scalar("learn/K_error_after_max", worst(h["K_error_after"]), h["sample"])
            w.add_scalar("learn/excess_cost_after_max",
                         max(math.inf if v is None else v for v in h["excess_cost_after"]), h["sample"])
            w.add_scalar("learn/N_j", h["N_j"], h["sample"])
        stat = series["stat"].amax(0)                                   # (T,)
        err_before, err_after = series["K_err_before"].amax(0), series["K_err_after"].amax(0)
        for mode, first, last in phases:
            for k in range(first, min(last, stat.shape[0])):
                if mode == "run":
                    w.add_scalar("run/detector_statistic_max", float(stat[k]), k)
        for k in range(err_before.shape[0]):
            w.add_scalar("error/K_before_max", float(err_before[k]), k)
            w.add_scalar("error/K_after_max", float(err_after[k]), k)


def _figure(result: dict, run_dir: Path, config: dict) -> None:
    from ..figures import load_step_figure, save, to_tensorboard   # matplotlib: 0.3 s, only for this figure
    path = save(load_step_figure(result), run_dir / "online.png")
    if config["logging"]["tensorboard"]:
        to_tensorboard(run_dir, {"online/load_step": path})
    result["figure"] = str(path)


def format_online(result: dict, run_dir) -> str:
    def g(v, fmt="{:.3g}"):
        return "n/a" if v is None else fmt.format(v)
    T = result["sampling_period_s"]
    at = result["step_at"]
    lines = [
        f"run        {run_dir}",
        f"load step  at sample {at}" + (f" ({at * T:.4f} s)" if T else "")
        + f": plant {result['plant_after']}",
        f"detector   relative Bellman residual over {result['detector_window']} samples > "
        f"{result['threshold']:g}; false alarms before the step: {result['false_alarms']}",
        f"detected   at sample {g(result['detected_at'], '{}')} "
        f"(delay {g(result['detection_delay_samples'], '{}')} samples)",
        f"recovered  at sample {g(result['recovered_at'], '{}')}: "
        f"{g(result['recovery_samples'], '{}')} samples"
        + (f" = {result['recovery_s']:.4f} s after the step" if result["recovery_s"] is not None else ""),
        f"max|K - K*(after)| {', '.join(g(v) for v in result['K_error_after'])}   status "
        f"{', '.join(result['status'])}",
        f"wall time  {result['wall_time_s']:.2f} s",
    ]
    return "\n".join(lines)


def _parser():
    return command_parser("torch-msql online", __doc__.split("\n\n")[0])


def main(argv: list[str] | None = None) -> int:
    """``torch-msql online --config FILE [--run-dir DIR] [--set KEY=VALUE ...]``."""
    return run_main(_online, _parser().parse_args(argv))


def _online(args) -> int:
    run_online(config_from_args(args), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
