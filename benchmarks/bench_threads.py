"""Benchmark: the same sweep with 1 and with 2 (torch's default here) intra-op threads, each in a
fresh subprocess, side by side. This is how the ``threads`` config key's default was chosen.

    python benchmarks/bench_threads.py [--episodes 256 1024] [--threads 1 2]

Prints the CPU time and wall time of the whole process per setting and the ratio to 1 thread.
The sweep is the paper's inverter, Ro over 40..60 ohm, gamma 0.5 (benchmarks/sweep.py).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sweep import run_sweep_subprocess  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    print(f"{'episodes':>8s} {'threads':>7s} {'cpu s':>8s} {'wall s':>8s} {'cpu / 1 thread':>15s}")
    for B in args.episodes:
        first = None
        for t in args.threads:
            env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
            m = run_sweep_subprocess(B, extra=[f"threads={t}"], env=env)
            first = first or m["cpu_s"]
            print(f"{B:8d} {t:7d} {m['cpu_s']:8.2f} {m['wall_s']:8.2f} {m['cpu_s'] / first:15.2f}")


if __name__ == "__main__":
    main()
