"""One run of a resolved config: the learner's iterations, each checkpointed, then result.json.

:func:`run_experiment` is what ``torch-msql train`` (:mod:`.train_command`), the shards of a
sweep (:mod:`.sharded`) and the studies call. It checks the config (one message, nothing
written), computes the model-based optimum H*, K* to measure against, runs the learner
(batched over episodes), logs each iteration to TensorBoard (:mod:`.scalars`), evaluates the
learned gain and writes ``config.yaml`` and ``result.json`` (:mod:`.result`) into a fresh run
folder. After every iteration ``checkpoint.pt`` is written (atomically); a signal stops the run
after the iteration in progress with a resumable folder (:class:`RunInterrupted`).
"""

from __future__ import annotations

import functools
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

from .build import build_ground_truth, build_learner, build_problem, resolve_device
from .checkpoint import GracefulStop, config_fingerprint, load_checkpoint, restore, save_checkpoint, snapshot
from .exits import INTERRUPTS, Interrupted, signal_name
from .episodes import select_episodes
from .limits import check_data_size
from ..errors import ConfigError, MsqlInputError
from ..threads import set_threads
from ..formatting import yaml_text
from .result import TIMING_FIELDS, IterationCost, history_record, result_fields
from .scalars import ScalarLogger
from .tracking_plot import write_tracking_figure
from ..system.protocol import is_black_box, model_problem
from ..system.validation import check_fields, recording
from .rundir import atomic_write_json, atomic_write_text, claim_run_dir, discard_run_dir, new_run_dir
from .summary import format_summary

__all__ = ["run_experiment", "RunInterrupted", "TIMING_FIELDS"]

class RunInterrupted(Interrupted):
    """A signal stopped the run; its folder holds the last completed iteration (resumable)."""

    def __init__(self, signal_name: str, run_dir: Path, iteration: int):
        super().__init__(signal_name, f"interrupted by {signal_name} after iteration {iteration}; "
                         f"{run_dir} holds its H and K; continue with: torch-msql resume {run_dir} "
                         f"(or python -m torch_msql.train --resume {run_dir})")
        self.run_dir, self.iteration = Path(run_dir), iteration


def _progress(config: dict, total: int):
    mode = config["logging"]["progress"]
    show = mode == "always" or (mode == "auto" and sys.stderr.isatty() and total > 20)
    if not show:
        return None
    return tqdm(total=total, desc="iterations", unit="it", leave=False)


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
    logger = ScalarLogger(run_dir, config["logging"]["tensorboard"], config, learner, truth)
    learner.attach_run_dir(run_dir, config["logging"]["tensorboard"])   # the critic's own logger

    start = time.perf_counter()
    wall = lambda: time.perf_counter() - start  # noqa: E731
    bar = _progress(config, learner.settings.max_iterations)
    cost = IterationCost(problem, truth)
    try:
        with recording(problem) as recorder:   # the validation model's check, on the plant's data
            while not learner.done and stop.requested is None:
                info = learner.step()
                record = history_record(info, learner, truth, cost)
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
        result = result_fields(config, problem, truth, learner, history, "failed", snap["elapsed"], False, cost)
        result["error"] = f"{type(exc).__name__}: {exc}"
        atomic_write_json(run_dir / "result.json", result, compact=True)
        raise
    finally:
        if bar is not None:
            bar.close()
    learn_time = elapsed + wall()

    if stop.requested is not None:
        result = result_fields(config, problem, truth, learner, history, "interrupted", snap["elapsed"], False, cost)
        result["interrupted_by"] = stop.requested
        result["wall_time_s"] = wall()
        atomic_write_json(run_dir / "result.json", result, compact=True)
        logger.close(result)
        raise RunInterrupted(stop.requested, run_dir, learner.iteration)
    result = result_fields(config, problem, truth, learner, history, "completed", learn_time, True, cost)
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
