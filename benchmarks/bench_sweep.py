"""Benchmark: a whole-process sweep, this revision against the per-episode NumPy loop and against
an earlier revision, each in a fresh subprocess, side by side in one run.

    OMP_NUM_THREADS=1 python benchmarks/bench_sweep.py [--episodes 1024] [--loop-stride 8]
        [--base-episodes 4096] [--base /tmp/perf_base] [--base-threads-default]

The sweep: configs/ro_sweep.yaml with Ro spread over 40..60 ohm, gamma 0.5 (benchmarks/sweep.py),
whole process: imports, ground truth, learning, evaluation, checkpoints, result.json.
1. ``--episodes`` against benchmarks/numpy_loop.py, the same learning one episode at a time in
   NumPy with the iterations the batched run gave each episode (learning only: no ground truth,
   evaluation or files, which favours the loop). With ``--loop-stride S`` the loop runs every
   S-th episode and its time is scaled by S (it is a loop over independent episodes); S 1 runs
   them all.
2. ``--base-episodes`` against the revision checked out at ``--base`` (a git worktree, made by
   ``git worktree add --detach /tmp/perf_base db5e441`` when missing), run by the same worker.
   ``--base-threads-default``: also the base with torch's default threads (it has no threads key).
Times are CPU seconds of each process (the machine is shared; wall seconds beside them).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sweep import run_sweep_subprocess  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BASE_COMMIT = "db5e441"


def numpy_loop(episodes: int, iterations: list[int], stride: int, gamma: float) -> dict:
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as fh:
        json.dump(iterations, fh)
    try:
        out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "numpy_loop.py"), "--episodes",
                              str(episodes), "--gamma", str(gamma), "--iterations", fh.name, "--stride",
                              str(stride)], capture_output=True, text=True, check=True)
    finally:
        os.unlink(fh.name)
    return json.loads(out.stdout)


def ensure_base(path: Path) -> None:
    if not (path / "torch_msql").is_dir():
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), BASE_COMMIT], check=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--loop-stride", type=int, default=8)
    ap.add_argument("--base-episodes", type=int, default=4096)
    ap.add_argument("--base", type=Path, default=Path("/tmp/perf_base"))
    ap.add_argument("--base-threads-default", action="store_true")
    ap.add_argument("--gamma", type=float, default=0.5)
    args = ap.parse_args()
    env = dict(os.environ)
    print(f"OMP_NUM_THREADS={env.get('OMP_NUM_THREADS', 'unset')}, CPU seconds of the whole process")

    if args.episodes:
        ours = run_sweep_subprocess(args.episodes, gamma=args.gamma)
        loop = numpy_loop(args.episodes, ours["iterations"], args.loop_stride, args.gamma)
        ran = len(loop["K"])
        scale = args.episodes / ran
        K_ours = [ours["K"][b][0] for b in range(0, args.episodes, args.loop_stride)]
        gap = max(abs(a - b) for ka, kb in zip(loop["K"], K_ours) for a, b in zip(ka, kb))
        print(f"\n{args.episodes} episodes, {ours['iteration']} iterations at most, {ours['statuses']}")
        print(f"  this revision         cpu {ours['cpu_s']:8.2f} s  wall {ours['wall_s']:8.2f} s  "
              f"(import torch {ours['import_torch_s']:.2f} s, package {ours['import_package_s']:.2f} s, "
              f"run {ours['run_s']:.2f} s: evaluation {100 * ours['evaluation_s'] / ours['run_s']:.1f}%, "
              f"ground truth {100 * ours['ground_truth_s'] / ours['run_s']:.1f}%)")
        print(f"  NumPy loop            cpu {loop['cpu_s'] * scale:8.2f} s  wall {loop['wall_s'] * scale:8.2f} s  "
              f"({ran} episodes run{'' if ran == args.episodes else f', times {scale:g}'})")
        print(f"  speed-up {loop['cpu_s'] * scale / ours['cpu_s']:.1f}x (CPU), "
              f"{loop['wall_s'] * scale / ours['wall_s']:.1f}x (wall); loop K vs batched K max|diff| {gap:.1e} "
              "(its plant from scipy's expm, 1e-14 off torch's)")

    if args.base_episodes:
        ensure_base(args.base)
        ours = run_sweep_subprocess(args.base_episodes, gamma=args.gamma)
        base = run_sweep_subprocess(args.base_episodes, gamma=args.gamma, pythonpath=str(args.base))
        head = subprocess.run(["git", "-C", str(args.base), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True).stdout.strip() or str(args.base)     # the revision checked out there
        print(f"\n{args.base_episodes} episodes, {ours['iteration']} iterations at most, {ours['statuses']}")
        print(f"  this revision         cpu {ours['cpu_s']:8.2f} s  wall {ours['wall_s']:8.2f} s  "
              f"run {ours['run_s']:.2f} s")
        print(f"  base {head:13s} cpu {base['cpu_s']:8.2f} s  wall {base['wall_s']:8.2f} s  "
              f"run {base['run_s']:.2f} s  {base['statuses']}")
        for who, m in (("this revision", ours), (f"base {head}", base)):
            print(f"    {who}: package import {m['import_package_s']:.2f} s above import torch; of the run: "
                  f"evaluation {100 * m['evaluation_s'] / m['run_s']:.1f}%, "
                  f"ground truth {100 * m['ground_truth_s'] / m['run_s']:.1f}%")
        print(f"  speed-up {base['cpu_s'] / ours['cpu_s']:.1f}x whole process, {base['run_s'] / ours['run_s']:.1f}x "
              "run_experiment alone (CPU)")
        if args.base_threads_default:
            free = {k: v for k, v in env.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
            base2 = run_sweep_subprocess(args.base_episodes, gamma=args.gamma, env=free, pythonpath=str(args.base))
            print(f"  base, default threads cpu {base2['cpu_s']:8.2f} s  wall {base2['wall_s']:8.2f} s  "
                  f"({base2['threads']} threads): {base2['cpu_s'] / ours['cpu_s']:.1f}x (CPU), "
                  f"{base2['wall_s'] / ours['wall_s']:.1f}x (wall)")


if __name__ == "__main__":
    main()
