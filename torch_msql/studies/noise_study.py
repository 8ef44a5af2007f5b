"""Noise study: the learned gain's error against the level of measurement noise and process
disturbance, from real runs of the training pipeline, written as a markdown table.

    torch-msql noise-study [--out docs/noise.md] [--replicas 5]

For every (plant config, noise kind, sample count) one batched run holds all levels times all
replicas as episodes (each episode draws its own noise), through :func:`train.run_experiment`
exactly as the command line runs it. The evaluation stays noise-free. Reported per level:
median and largest max|K - K*| over the replicas, and the statuses they ended with.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from ..run.config import load_config
from ..run.experiment import run_experiment

__all__ = ["study", "format_table", "main"]

ROOT = Path(__file__).resolve().parents[2]
LEVELS = (0.0, 1e-10, 1e-8, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2)
# config, max_iterations (a noise floor keeps dH from reaching tol), row multiples to try (the
# unstable plant runs K^0 = 0 open loop in iteration 1: 3x its 40 rows is growth 1.1^120 ~ 1e5
# and more, which intermediate policies push past the divergence bound even without noise)
PLANTS = {
    "paper": ("configs/paper.yaml", 20, (1, 4)),
    "unstable": ("configs/unstable.yaml", 40, (1,)),
}


def study(plant: str, kind: str, levels, replicas: int, samples: int = 1, seed: int = 0,
          max_iterations: int | None = None) -> list[dict]:
    """One batched run; a row per level: level, K errors over the replicas, statuses.
    ``samples``: rows per iteration as a multiple of the config's."""
    path, iterations, _ = PLANTS[plant]
    config = load_config(ROOT / path)
    config = copy.deepcopy(config)
    config["name"] = f"noise-{plant}-{kind}"
    config["seed"] = seed
    config["noise"][kind] = [float(level) for level in levels for _ in range(replicas)]
    config["learner"]["max_iterations"] = max_iterations or iterations
    config["learner"]["samples"] *= samples
    config["logging"]["tensorboard"] = False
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
            "plant": plant, "kind": kind, "level": float(level),
            "samples": config["learner"]["samples"], "replicas": replicas,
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


HEADER = """# Noise against the learned gain

Measurement noise (std of Gaussian noise added to every measured y) and process disturbance
(std of Gaussian noise added to every state x[k+1]) in the learner's data only; the noise-free
evaluation and the model-based K* are unchanged. Each row: {replicas} episodes with their own
noise draws, in one batched run of the training pipeline (`train.run_experiment`), seed 0.
Statuses are those the runs report (see README, statuses). Produced by

    {command}

in {seconds:.0f} s on 2 CPU cores. Signal sizes: both references have amplitude 1; the
`paper` plant (UPS inverter, T = 1e-4 s, eq. 47 probing of peak about 0.023, gamma 0.009) and
the `unstable` plant (eigenvalues 1.1 and 0.9, T = 0.01 s, Gaussian probing of std 0.5,
gamma 0.8), window_start schedule. "median cond": condition number of the (equilibrated)
least-squares features in each episode's last active iteration.

How to read it: value iteration on noisy data never meets its tolerance, so a noisy run ends
`not_converged` (flagged, with the K it reached) unless the noise is so small that dH still
falls below tol; where the noise makes an intermediate gain destabilize the plant, the run
ends `diverged` with the H and K of the last iteration inside the divergence bound. Each
status's one-line message and numbers are in result.json (`status_detail`).

"""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="torch-msql noise-study", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="docs/noise.md", help="markdown file to write")
    p.add_argument("--replicas", type=int, default=5)
    p.add_argument("--levels", default=",".join(f"{x:g}" for x in LEVELS))
    p.add_argument("--plants", default=",".join(PLANTS))
    p.add_argument("--kinds", default="measurement,process")
    p.add_argument("--samples", default=None,
                   help="rows per iteration, as multiples of the config's (comma separated); "
                   "default: per plant (paper 1,4; unstable 1)")
    args = p.parse_args(argv)
    levels = [float(x) for x in args.levels.split(",")]
    start = time.perf_counter()
    rows = []
    for plant in args.plants.split(","):
        for kind in args.kinds.split(","):
            multiples = args.samples.split(",") if args.samples else PLANTS[plant][2]
            for samples in multiples:
                rows += study(plant, kind, levels, args.replicas, int(samples))
                print(format_table(rows[-len(levels):]).split("\n", 2)[-1], flush=True)
    given = sys.argv[1:] if argv is None else argv
    command = " ".join(["torch-msql noise-study", *given])
    text = HEADER.format(replicas=args.replicas, command=command, seconds=time.perf_counter() - start)
    text += format_table(rows) + "\n"
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
