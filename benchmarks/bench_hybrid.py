"""Benchmark: iterations and transitions of value iteration (beta 4), policy iteration and the
hybrid learner from K0 = 0, per discount, on the paper's plant and an open-loop unstable plant.

    python benchmarks/bench_hybrid.py [--gammas 0.009 0.5 0.9 0.99] [--max-iterations 200]
                                      [--noise 0 1e-6 1e-4]

Plants: configs/hybrid_gamma099.yaml (the paper's inverter, eq. 47 probing, 30 rows) and
configs/hybrid_unstable.yaml (third order, eigenvalues 1.1, 0.7, 0.4), with cost.gamma and
learner.method overridden. Columns: the method's own stop (status, iterations, transitions per
episode) and, measured against the Riccati K*, the first iteration whose K is within 1e-6 of K*
(relative, max|K - K*| / max|K*|) with the transitions used by then. Policy iteration from K0 = 0
is "refused" where K = 0 does not stabilize the plant (the run's own model-side check).
``--noise``: noise.measurement levels (std on y; both references have amplitude 1, so these are
relative to the reference too), one table block per level.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from torch_msql.errors import PlantError
from torch_msql.run.build import build_learner, build_problem
from torch_msql.run.config import apply_overrides, load_config

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
PLANTS = {"paper": "hybrid_gamma099.yaml", "unstable": "hybrid_unstable.yaml"}
METHODS = ("value_iteration", "policy_iteration", "hybrid")
REL = 1e-6


def measure(config: dict) -> dict | None:
    """One run; None where the learner refuses its start."""
    problem = build_problem(config)
    truth = problem.ground_truth()
    try:
        learner = build_learner(config, problem)
    except PlantError:
        return None
    scale = float(truth.K.abs().max())
    reached = None
    while not learner.done:
        learner.step()
        rel = float((learner.K - truth.K).abs().max()) / scale
        if reached is None and rel <= REL:
            reached = (learner.iteration, int(learner.transitions.max()))
    rel = float((learner.K - truth.K).abs().max()) / scale
    return {"status": learner.status()[0], "iterations": int(learner.iterations.max()),
            "transitions": int(learner.transitions.max()), "rel": rel, "reached": reached}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gammas", type=float, nargs="+", default=[0.009, 0.5, 0.9, 0.99])
    ap.add_argument("--max-iterations", type=int, default=200)
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0], help="noise.measurement levels")
    args = ap.parse_args()
    start = time.perf_counter()
    head = (f"{'noise':>6s} {'plant':9s} {'gamma':>6s} {'method':17s} {'status':14s} {'iters':>6s} "
            f"{'transitions':>12s} {'K rel err':>10s} {'K<=1e-6 at':>11s} {'transitions':>12s}")
    print(head)
    print("-" * len(head))
    for noise in args.noise:
        for plant, name in PLANTS.items():
            base = load_config(CONFIGS / name)
            for gamma in args.gammas:
                for method in METHODS:
                    config = apply_overrides(base, {"cost.gamma": gamma, "learner.method": method,
                                                    "learner.max_iterations": args.max_iterations,
                                                    "noise.measurement": noise,
                                                    "logging.tensorboard": False})
                    r = measure(config)
                    row = f"{noise:6g} {plant:9s} {gamma:6g} {method:17s} "
                    if r is None:
                        print(row + "refused")
                        continue
                    at, tr = r["reached"] if r["reached"] else ("never", "-")
                    print(row + f"{r['status']:14s} {r['iterations']:6d} {r['transitions']:12d} "
                          f"{r['rel']:10.1e} {at!s:>11s} {tr!s:>12s}")
    print(f"\ntotal {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
