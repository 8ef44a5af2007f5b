"""Command line: learn a tracking controller from a YAML config.

    python -m torch_msql.train --config configs/paper.yaml [--run-dir DIR]

Reads and checks the config (exit 2 with one message if anything is wrong, nothing written),
computes the model-based optimum H*, K* to measure against, runs the learner (batched over
episodes), logs each iteration to TensorBoard, evaluates the learned gain in a noise-free
rollout and writes ``config.yaml`` and ``result.json`` into a fresh run folder.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import traceback
from pathlib import Path

import torch
import yaml

from .build import build_ground_truth, build_learner, build_problem, resolve_device
from .config import load_config
from .errors import MsqlInputError
from .evaluation import rollout, tracking_rms
from .rundir import atomic_write_json, atomic_write_text, claim_run_dir, new_run_dir
from .summary import format_summary

__all__ = ["main", "run_experiment"]


def _max_abs(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """max|a - b| per episode: ``(batch, ...)`` -> ``(batch,)``."""
    return (a - b).abs().flatten(1).amax(-1)


def _floats(t: torch.Tensor) -> list:
    """A tensor as nested lists with NaN and Inf written as null (strict JSON)."""
    values = t.detach().cpu().double().tolist()

    def clean(v):
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v if math.isfinite(v) else None
    return clean(values)


class _Logger:
    """TensorBoard scalars grouped by phase (convergence/, error/, data/, schedule/, eval/)."""

    def __init__(self, run_dir: Path, enabled: bool, config: dict):
        self.writer = None
        if enabled:
            from torch.utils.tensorboard import SummaryWriter
            self.writer = SummaryWriter(log_dir=str(run_dir))
            self.writer.add_text("config", "```yaml\n" + yaml.safe_dump(config, sort_keys=False) + "\n```")

    def iteration(self, j: int, record: dict):
        if self.writer is None:
            return
        w = self.writer
        for key, tag in (("dH", "convergence/dH"), ("H_error", "error/H"), ("K_error", "error/K")):
            values = torch.tensor([v for v in record[key] if v is not None] or [math.nan])
            w.add_scalar(f"{tag}_max", values.max().item(), j)
            w.add_scalar(f"{tag}_median", values.median().item(), j)
        w.add_scalar("schedule/N_j", record["N_j"], j)
        w.add_scalar("data/rank_min", min(record["rank"]), j)
        conds = [c for c in record["cond"] if c is not None]
        w.add_scalar("data/log10_cond_max", math.log10(max(conds)) if conds else math.inf, j)

    def close(self, result: dict):
        if self.writer is None:
            return
        for key in ("tracking_rms", "tracking_rms_star"):
            values = [v for v in result["evaluation"][key] if v is not None]
            if values:
                self.writer.add_scalar(f"eval/{key}_max", max(values), 0)
        self.writer.flush()
        self.writer.close()


def _progress(config: dict, total: int):
    mode = config["logging"]["progress"]
    show = mode == "always" or (mode == "auto" and sys.stderr.isatty() and total > 20)
    if not show:
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc="iterations", unit="it", leave=False)


def run_experiment(config: dict, run_dir: str | Path | None = None, *, root: str | Path = "runs",
                   echo: bool = True) -> dict:
    """Run one resolved config end to end; returns the result dict written to result.json."""
    torch.manual_seed(config["seed"])
    device = resolve_device(config["device"])
    problem = build_problem(config, device)
    truth = build_ground_truth(problem)       # raises before anything is written
    learner = build_learner(config, problem)
    run_dir = claim_run_dir(run_dir) if run_dir is not None else new_run_dir(config["name"], root)
    atomic_write_text(run_dir / "config.yaml", yaml.safe_dump(config, sort_keys=False))
    logger = _Logger(run_dir, config["logging"]["tensorboard"], config)

    start = time.perf_counter()
    history = []
    bar = _progress(config, learner.settings.max_iterations)
    while not learner.done:
        info = learner.step()
        record = {
            "iteration": info.iteration, "N_j": info.N_j, "dH": _floats(info.dH),
            "H_error": _floats(_max_abs(learner.H, truth.H)),
            "K_error": _floats(_max_abs(learner.K, truth.K)),
            "rank": info.rank.cpu().tolist(), "cond": _floats(info.cond),
        }
        history.append(record)
        logger.iteration(info.iteration, record)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    learn_time = time.perf_counter() - start

    ev = config["evaluation"]
    rms = tracking_rms(rollout(problem, learner.K, ev["steps"]).e, ev["tail"])
    rms_star = tracking_rms(rollout(problem, truth.K, ev["steps"]).e, ev["tail"])
    result = {
        "name": config["name"],
        "method": config["learner"]["method"],
        "schedule": config["learner"]["exploration"]["schedule"],
        "episodes": problem.batch,
        "H": _floats(learner.H), "K": _floats(learner.K),
        "H_star": _floats(truth.H), "K_star": _floats(truth.K),
        "H_error": _floats(_max_abs(learner.H, truth.H)),
        "K_error": _floats(_max_abs(learner.K, truth.K)),
        "converged": learner.converged.cpu().tolist(),
        "status": learner.status(),
        "iterations": learner.iterations.tolist(),
        "transitions": learner.transitions.tolist(),
        "riccati_residual": _floats(truth.residual),
        "history": history,
        "evaluation": {"steps": ev["steps"], "tail": ev["tail"],
                       "tracking_rms": _floats(rms), "tracking_rms_star": _floats(rms_star)},
        "learn_time_s": learn_time,
        "wall_time_s": time.perf_counter() - start,
    }
    atomic_write_json(run_dir / "result.json", result)
    logger.close(result)
    if echo:
        print(format_summary(result, run_dir))
    return result


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m torch_msql.train", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=True, help="YAML config file")
    p.add_argument("--run-dir", default=None, help="output folder (new or empty); default: a fresh "
                   "folder under runs/")
    p.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        config = load_config(args.config)
        run_experiment(config, args.run_dir)
    except MsqlInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # an internal error: one line unless --debug
        if args.debug:
            traceback.print_exc()
        else:
            print(f"internal error: {type(exc).__name__}: {exc} (run with --debug for the traceback)",
                  file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
