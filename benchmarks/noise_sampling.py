"""Sampling guidance under measurement noise: does a longer window, downsampling (a larger T) or
averaging before downsampling help the paper's plant?

    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/noise_sampling.py [--rows 1000] [--iterations 10]

The paper samples a 50 Hz reference at 10 kHz (T = 1e-4 s), so consecutive outputs are nearly
equal. Every case: the paper's plant at gamma 0.9, Q 0.1, R 0.001, gaussian probing of 20% of the
reference, value iteration from K0 = 0 (beta 4) with the instrumental-variable estimator and with
least squares, measurement noise 1e-3 of the reference on every sample, three noise draws.
Printed: the median and worst excess cost J(K)/J(K*) - 1 (each case against its own K*, from 64
excited windows) and the median relative K error. "average d" is an idealized pre-filter: the mean
of the d fast samples in each slow period has d times less noise variance, so it runs at T = d 1e-4
with the noise std divided by sqrt(d) (the filter's own half-period lag is left out).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from torch_msql.run.build import build_learner, build_probing, build_problem
from torch_msql.run.config import apply_overrides
from torch_msql.studies.noise_study import excess_cost, plant_config

NOISE = 1e-3
CASES = [  # label, window N, T (s), noise std
    ("T 1e-4, N 2 (the paper)", 2, 1e-4, NOISE),
    ("T 1e-4, N 3", 3, 1e-4, NOISE),
    ("T 1e-4, N 4", 4, 1e-4, NOISE),
    ("T 2e-4, N 2 (every 2nd sample)", 2, 2e-4, NOISE),
    ("T 5e-4, N 2 (every 5th)", 2, 5e-4, NOISE),
    ("T 1e-3, N 2 (every 10th)", 2, 1e-3, NOISE),
    ("T 5e-4, N 2, average 5", 2, 5e-4, NOISE / math.sqrt(5)),
    ("T 1e-3, N 2, average 10", 2, 1e-3, NOISE / math.sqrt(10)),
]


def run(window: int, T: float, noise: float, estimator: str, rows: int, iterations: int, draws: int = 3):
    config = apply_overrides(plant_config("paper_gamma09"), {
        "learner.window": window, "plant.T": T, "learner.estimator": estimator, "learner.samples": rows,
        "learner.max_iterations": iterations, "noise.measurement": [noise] * draws})
    problem = build_problem(config)
    truth = problem.ground_truth()
    learner = build_learner(config, problem, build_probing(config, problem))
    while not learner.done:
        learner.step()
    excess = excess_cost(config, learner.K).tolist()
    rel = ((learner.K - truth.K).abs().flatten(1).amax(-1) / truth.K.abs().flatten(1).amax(-1)).tolist()
    return statistics.median(excess), max(excess), statistics.median(rel)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rows", type=int, default=1000)
    p.add_argument("--iterations", type=int, default=10)
    args = p.parse_args()
    torch.manual_seed(0)
    print(f"rows {args.rows} per iteration, {args.iterations} iterations, noise {NOISE:g} per sample\n")
    print("| case | estimator | median excess cost | worst | median max|K - K*| / max|K*| |")
    print("| --- | --- | --- | --- | --- |")
    start = time.perf_counter()
    for label, window, T, noise in CASES:
        for estimator in ("iv", "lstsq"):
            med, worst, rel = run(window, T, noise, estimator, args.rows, args.iterations)
            print(f"| {label} | {estimator} | {med:.1e} | {worst:.1e} | {rel:.1e} |", flush=True)
    print(f"\n{time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
