"""Benchmark: one batched learner over B episodes against a Python loop of B single-episode
learners (the baseline), side by side in one process, plus the least-squares kernel alone.

    python benchmarks/bench_batch.py [--sizes 1 16 128 1024] [--loop-max 64] [--device cpu]

Prints wall time per episode. Episodes are the paper's inverter with Ro spread over 40..60 ohm.
"""

from __future__ import annotations

import argparse
import time

import torch

import torch_msql as tm
from torch_msql.learning.lstsq import solve_bellman_lstsq


def problem(batch: int, device) -> tm.TrackingProblem:
    Ro = torch.linspace(40.0, 60.0, batch).tolist() if batch > 1 else [50.0]
    plant = tm.LinearPlant.ups_inverter(Ro=Ro, device=device)
    ref = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4, device=device)
    return tm.TrackingProblem(plant, ref, 0.1, 0.001, 0.009, 2)


def learn(prob: tm.TrackingProblem) -> tm.MultistepQLearner:
    probing = tm.Probing("paper", 0.001, prob.batch, 1, seed=0, device=prob.x0.device)
    learner = tm.MultistepQLearner(prob, tm.LearnerSettings(max_iterations=10), probing)
    while not learner.done:
        learner.step()
    return learner


def timed(fn, repeat: int = 3) -> float:
    fn()                                             # warm-up
    best = float("inf")
    for _ in range(repeat):
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 16, 128, 1024])
    ap.add_argument("--loop-max", type=int, default=64, help="largest B for the loop baseline")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, device {device}, threads {torch.get_num_threads()}")
    print(f"{'B':>6s} {'batched s':>10s} {'us/episode':>11s} {'loop s':>9s} {'us/episode':>11s} {'speed-up':>9s}")
    for B in args.sizes:
        t_batch = timed(lambda: learn(problem(B, device)), repeat=2)
        line = f"{B:6d} {t_batch:10.3f} {1e6 * t_batch / B:11.0f}"
        if B <= args.loop_max:
            t_loop = timed(lambda: [learn(problem(1, device)) for _ in range(B)], repeat=1)
            line += f" {t_loop:9.3f} {1e6 * t_loop / B:11.0f} {t_loop / t_batch:9.1f}x"
        print(line)

    print("\nleast squares alone (40 x 28 systems, scaled, with rank and condition number)")
    g = torch.Generator().manual_seed(0)
    for B in args.sizes:
        Phi = torch.randn(B, 40, 28, generator=g, dtype=torch.float64).to(device)
        Y = torch.randn(B, 40, generator=g, dtype=torch.float64).to(device)
        t_batch = timed(lambda: solve_bellman_lstsq(Phi, Y))
        t_loop = timed(lambda: [solve_bellman_lstsq(Phi[b:b + 1], Y[b:b + 1]) for b in range(B)], 1)
        print(f"{B:6d} batched {1e6 * t_batch / B:8.1f} us/system   loop {1e6 * t_loop / B:8.1f} "
              f"us/system   {t_loop / t_batch:6.1f}x")


if __name__ == "__main__":
    main()
