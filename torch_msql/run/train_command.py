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

import json
import os
import sys
from pathlib import Path

from .checkpoint import CHECKPOINT
from .config import load_config
from .exits import command_parser, config_from_args, run_main
from .experiment import run_experiment
from ..errors import ConfigError

__all__ = ["main"]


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
