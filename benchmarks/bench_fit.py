"""``fit`` on a long log: per-iteration time with the rows factored once (fixed features, issue 21)
against a fresh least squares on every row each iteration, side by side in one process.

    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_fit.py [--rows 100000 1000000] [--iterations 4]

The log: the paper's inverter (order 2, T = 1e-4 s), a 50 Hz reference, white-noise input (std
0.1 V about the reference's tracking input), one episode; window N = 2, gamma 0.9, one-step value
iteration from H = 0 (what ``torch-msql fit`` runs). Each iteration is one
``learner.learn(rows, 1)`` as in :func:`torch_msql.run.fit.fit_recording`; "fixed" calls
``fix_rows`` first, so its first iteration includes the one QR of all rows. Printed per size: the
times of iterations 1..n of both, each later iteration over the first, and max|K_fixed - K_fresh|
over max|K| after the last iteration.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from torch_msql.learning.recorded import fit_exosystem, recorded_problem, recorded_transitions
from torch_msql.learning.value_iteration import LearnerSettings, MultistepQLearner
from torch_msql.system.plant import LinearPlant


def log(samples: int, seed: int = 0):
    """``u, y, r, w (1, samples, .)`` of the inverter under white noise plus a sine feed-forward."""
    plant = LinearPlant.ups_inverter()
    A, B, C = (t[0].numpy() for t in (plant.A, plant.B, plant.C))
    wT = 2 * np.pi * 50.0 * 1e-4
    F = np.array([[np.cos(wT), np.sin(wT)], [-np.sin(wT), np.cos(wT)]])
    rng = np.random.default_rng(seed)
    x, w = np.zeros(2), np.array([0.0, 1.0])
    out = np.empty((samples, 1 + 1 + 1 + 2))
    noise = rng.standard_normal(samples)
    for k in range(samples):
        u = np.array([w[1] + 0.1 * noise[k]])
        out[k] = [*u, *(C @ x), w[0], *w]
        x, w = A @ x + B @ u, F @ w
    t = torch.as_tensor(out).unsqueeze(0)
    return t[..., 0:1], t[..., 1:2], t[..., 2:3], t[..., 3:5]


def learner_on(u, y, r, w):
    exo = fit_exosystem(w, r)[0]
    problem = recorded_problem(exo, 1, 0.1, 0.001, torch.tensor([0.9], dtype=torch.float64), 2)
    rows, scale = recorded_transitions(problem, u, y, r, w)
    settings = LearnerSettings(beta=0.0, max_iterations=1000, tol=1e-12)
    return MultistepQLearner(problem, settings, None, signal_scale=scale), rows


def times(u, y, r, w, iterations: int, fixed: bool):
    learner, rows = learner_on(u, y, r, w)
    if fixed:
        learner.fix_rows(rows)
    out = []
    for _ in range(iterations):
        start = time.perf_counter()
        learner.learn(rows, 1)
        out.append(time.perf_counter() - start)
    return out, learner.K


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rows", type=int, nargs="+", default=[100_000, 1_000_000])
    p.add_argument("--iterations", type=int, default=4)
    args = p.parse_args()
    torch.set_num_threads(1)
    for n in args.rows:
        signals = log(n + 2)
        fresh, K_fresh = times(*signals, args.iterations, fixed=False)
        fixed, K_fixed = times(*signals, args.iterations, fixed=True)
        gap = float((K_fixed - K_fresh).abs().max() / K_fresh.abs().max())
        print(f"rows {n:>9,}: iteration " + "  ".join(f"{j + 1:>7}" for j in range(args.iterations)))
        print("  fresh lstsq  (s)    " + "  ".join(f"{t:7.3f}" for t in fresh))
        print("  fixed rows   (s)    " + "  ".join(f"{t:7.3f}" for t in fixed))
        later = max(fixed[1:])
        print(f"  fixed: slowest later iteration / first = {later / fixed[0]:.4f}; "
              f"fresh iteration / fixed later = {np.median(fresh) / later:.1f}x; "
              f"max|K_fixed - K_fresh| / max|K| = {gap:.2e}", flush=True)


if __name__ == "__main__":
    main()
