"""Noise study: the learned gain's error against the level of measurement noise and process
disturbance, from real runs of the training pipeline, written as a markdown table.

    torch-msql noise-study --out DIR [--config PATH ...] [--set KEY=VALUE ...] [--replicas 5]

For every (config, noise kind, sample count) one batched run holds all levels times all
replicas as episodes (each episode draws its own noise), through :func:`run_experiment`
exactly as the command line runs it. The evaluation stays noise-free. Reported per level:
median and largest max|K - K*| over the replicas, and the statuses they ended with. Default
configs: the shipped presets ``paper`` and ``unstable`` (equal to configs/paper.yaml and
configs/unstable.yaml). Writes ``noise.md`` and ``noise.json`` into DIR (which may be docs/:
only the files of an earlier noise study are replaced).
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import torch

from ..errors import ConfigError
from ..run.config import apply_overrides, load_config
from ..run.exits import command_parser, run_main
from ..run.experiment import run_experiment
from ..run.rundir import atomic_write_json, atomic_write_text
from .describe import describe
from .outputs import claim_outputs
from .presets import load_preset

__all__ = ["PLANTS", "TITLE", "format_table", "main", "study"]

TITLE = "# Noise against the learned gain"
LEVELS = (0.0, 1e-10, 1e-8, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2)
# preset, max_iterations (a noise floor keeps dH from reaching tol), row multiples to try (the
# unstable plant runs K^0 = 0 open loop in iteration 1: 3x its 40 rows is growth 1.1^120 ~ 1e5
# and more, which intermediate policies push past the divergence bound even without noise)
PLANTS = {"paper": (20, (1, 4)), "unstable": (40, (1,))}


def study(plant: str | dict, kind: str, levels, replicas: int, samples: int = 1, seed: int = 0,
          max_iterations: int | None = None, overrides: list[str] | dict | None = None) -> list[dict]:
    """One batched run; a row per level: level, K errors over the replicas, statuses.
    ``plant``: a preset name of :data:`PLANTS` or a resolved config; ``samples``: rows per
    iteration as a multiple of the config's; ``max_iterations``: default the preset's (for a
    config: its own); ``overrides`` (``--set``): applied to a preset before the study's own
    settings (a config comes with them applied)."""
    if isinstance(plant, str):
        config, label, iterations = apply_overrides(load_preset(plant), overrides), plant, PLANTS[plant][0]
    else:
        config, label, iterations = plant, plant["name"], plant["learner"]["max_iterations"]
    config = apply_overrides(config, {
        "name": f"noise-{label}-{kind}", "seed": seed,
        f"noise.{kind}": [float(level) for level in levels for _ in range(replicas)],
        "learner.max_iterations": max_iterations or iterations,
        "learner.samples": config["learner"]["samples"] * samples,
        "logging.tensorboard": False, "logging.progress": "never"})
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        result = run_experiment(config, Path(tmp) / "run", echo=False)
        seconds = time.perf_counter() - start
    rows = []
    for i, level in enumerate(levels):
        part = slice(i * replicas, (i + 1) * replicas)
        errors = [e if e is not None else float("inf") for e in result["K_error"][part]]
        conds = [d["cond"] if d["cond"] is not None else float("inf") for d in result["status_detail"][part]]
        rows.append({
            "plant": label, "kind": kind, "level": float(level),
            "samples": config["learner"]["samples"], "replicas": replicas,
            "max_iterations": config["learner"]["max_iterations"],
            "K_error_median": statistics.median(errors), "K_error_max": max(errors),
            "status": dict(Counter(result["status"][part])),
            "iterations_median": statistics.median(result["iterations"][part]),
            "cond_median": statistics.median(conds),
            "seconds": seconds,
        })
    return rows


def _e(x: float) -> str:
    return "inf" if x == float("inf") else f"{x:.2e}"


def format_table(rows: list[dict]) -> str:
    lines = ["| plant | noise | std | rows/iter | median max\\|K-K*\\| | worst | median / std | "
             "statuses | median iterations | median cond |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        status = ", ".join(f"{k} {v}" for k, v in sorted(r["status"].items()))
        ratio = _e(r["K_error_median"] / r["level"]) if r["level"] > 0 else ""
        lines.append(f"| {r['plant']} | {r['kind']} | {r['level']:g} | {r['samples']} | "
                     f"{_e(r['K_error_median'])} | {_e(r['K_error_max'])} | {ratio} | {status} | "
                     f"{r['iterations_median']:g} | {_e(r['cond_median'])} |")
    return "\n".join(lines)


HEADER = """{title}

Produced by

    {command}

in {seconds:.0f} s ({threads} CPU threads, torch {torch}). Measurement noise (std of Gaussian noise added
to every measured y) and process disturbance (std of Gaussian noise added to every state x[k+1]) in
the learner's data only; the noise-free evaluation and the model-based K* are unchanged. Each row:
{replicas} episodes with their own noise draws, in one batched run of the training pipeline
(`run_experiment`), seed 0. Statuses are those the runs report (see README, statuses). "median
cond": condition number of the (equilibrated) least-squares features in each episode's last
active iteration. The configs:

{configs}

How to read it: value iteration on noisy data never meets its tolerance, so a noisy run ends
`not_converged` (flagged, with the K it reached) unless the noise is so small that dH still
falls below tol; where the noise makes an intermediate gain destabilize the plant, the run
ends `diverged` with the H and K of the last iteration inside the divergence bound. Each
status's one-line message and numbers are in result.json (`status_detail`).

"""


def _parser():
    # --out required and --config repeatable, in place of the shared ones
    p = command_parser("torch-msql noise-study", __doc__.split("\n\n")[0], conflict_handler="resolve")
    p.add_argument("--out", "--run-dir", dest="out", metavar="DIR", required=True,
                   help="folder for noise.md and noise.json (may be docs/)")
    p.add_argument("--config", action="append", default=None, metavar="FILE",
                   help="a config to study (repeatable); default: the presets paper and unstable; the --set "
                   "overrides apply to each")
    p.add_argument("--replicas", type=int, default=5)
    p.add_argument("--levels", default=",".join(f"{x:g}" for x in LEVELS))
    p.add_argument("--kinds", default="measurement,process")
    p.add_argument("--samples", default=None,
                   help="rows per iteration, as multiples of the config's (comma separated); default: per "
                   "preset (paper 1,4; unstable 1), 1 for a --config")
    p.add_argument("--max-iterations", type=int, default=None,
                   help="iteration limit; default: per preset (paper 20, unstable 40), a --config's own")
    return p


def _numbers(text: str, what: str, kind=float) -> list:
    try:
        values = [kind(x) for x in text.split(",")]
    except ValueError:
        raise ConfigError(f"--{what}: {text!r} is not a comma-separated list of numbers") from None
    if any(v < 0 for v in values) or (kind is int and any(v < 1 for v in values)):
        raise ConfigError(f"--{what}: {text!r}: every value must be {'at least 1' if kind is int else '>= 0'}")
    return values


def _noise_study(args, given: list[str]) -> int:
    """What the options ask for (see the module doc)."""
    levels = _numbers(args.levels, "levels")
    kinds = args.kinds.split(",")
    bad = [k for k in kinds if k not in ("measurement", "process")]
    if bad:
        raise ConfigError(f"--kinds: {bad[0]!r} is not a noise kind; choose measurement or process")
    if args.replicas < 1 or (args.max_iterations is not None and args.max_iterations < 1):
        raise ConfigError("--replicas and --max-iterations must be at least 1")
    multiples = _numbers(args.samples, "samples", int) if args.samples else None
    out = claim_outputs(args.out, "noise.md", TITLE, ("noise.json",))
    overrides = args.overrides
    plants = ([(path, apply_overrides(load_config(path), overrides)) for path in args.config] if args.config else
              [(f"the preset {name}", name) for name in PLANTS])
    start = time.perf_counter()
    rows, described = [], []
    for label, plant in plants:
        config = apply_overrides(load_preset(plant), overrides) if isinstance(plant, str) else plant
        described.append(f"- `{config['name'] if isinstance(plant, dict) else plant}` ({label}"
                         + "".join(f", `--set {o}`" for o in overrides) + f"): {describe(config)}.")
        for kind in kinds:
            for samples in multiples or (PLANTS[plant][1] if isinstance(plant, str) else (1,)):
                rows += study(plant, kind, levels, args.replicas, samples, max_iterations=args.max_iterations,
                              overrides=overrides)
                print(format_table(rows[-len(levels):]).split("\n", 2)[-1], flush=True)
    seconds = time.perf_counter() - start
    text = HEADER.format(title=TITLE, replicas=args.replicas, command=" ".join(["torch-msql noise-study", *given]),
                         seconds=seconds, threads=torch.get_num_threads(), torch=torch.__version__,
                         configs="\n".join(described))
    atomic_write_text(out / "noise.md", text + format_table(rows) + "\n")
    atomic_write_json(out / "noise.json", {"seconds": seconds, "rows": rows})
    print(f"wrote {out / 'noise.md'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``torch-msql noise-study``; the shared exit statuses (:mod:`torch_msql.run.exits`)."""
    given = sys.argv[1:] if argv is None else argv        # cited in noise.md
    return run_main(lambda args: _noise_study(args, given), _parser().parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
