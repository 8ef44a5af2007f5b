"""Issue 21: what keeping one-step rows across collections (``learner.reuse``) does to the excess
cost under measurement noise, against identify-then-design on the same total rows.

    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/noise_reuse.py [--probing config default] [--methods ...]
        [--noise 1e-3] [--scale S] [--episodes 3] [--seed 0] [--unweighted]

Base: configs/paper_gamma09.yaml (the paper's inverter at gamma 0.9), measurement noise 1e-3 of
the 1 V reference, ``learner.samples: 1000``, ``learner.max_iterations: 10`` (10,000 rows in
all), three episodes with their own draws (``--episodes``, ``--seed``: more, or other draws).
Probing: ``config`` (the file's: eq. 47, scale 0.001) or ``default`` (the schema's: gaussian,
0.05 of the reference); ``--scale S`` replaces the probing's scale, ``--noise`` the noise's std.
Methods: value iteration with one-step targets (beta 0) keeping every row (reuse all) or none,
the same without reuse on 10,000 rows per iteration (100,000 in all) by least squares and by
instrumental variables (whether more rows, or an estimator consistent under noise, would close
the gap), identify (which re-fits on every row so far), and value iteration at the defaults
(multistep, beta 4, no reuse). ``--unweighted``: also each reuse
case with the kept rows unweighted, as before ``kept_rows.row_scales`` (side by side in this
run). Printed per case: the three excess costs J(K)/J(K*) - 1 (exact from the noise-free model,
system/policy_cost), their median, the statuses and the time.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time
from pathlib import Path

from torch_msql.learning import kept_rows
from torch_msql.run.build import build_learner, build_probing, build_problem
from torch_msql.run.config import apply_overrides, load_config
from torch_msql.studies.noise_study import excess_cost

ROOT = Path(__file__).resolve().parent.parent
PROBING = {"config": {}, "default": {"learner.exploration.signal": "gaussian", "learner.exploration.scale": 0.05}}
METHODS = {
    "VI beta 0, reuse all": {"learner.beta": 0.0, "learner.reuse": "all"},
    "VI beta 0, reuse none": {"learner.beta": 0.0, "learner.reuse": "none"},
    "VI beta 0, none, 10000 rows": {"learner.beta": 0.0, "learner.reuse": "none", "learner.samples": 10000},
    "VI beta 0, iv, 10000 rows": {"learner.beta": 0.0, "learner.reuse": "none", "learner.samples": 10000,
                                  "learner.estimator": "iv"},
    "identify": {"learner.method": "identify"},
    "VI, the defaults": {},            # learner.beta 4, learner.reuse none: what a user gets
}
DEFAULT_METHODS = ["VI beta 0, reuse all", "VI beta 0, reuse none", "identify"]


def run(probing: str, method: str, noise: float = 1e-3, scale: float | None = None, episodes: int = 3,
        seed: int = 0) -> tuple[list[float], list[str], float]:
    config = apply_overrides(load_config(ROOT / "configs/paper_gamma09.yaml"), {
        "seed": seed, "noise.measurement": [noise] * episodes, "learner.samples": 1000, "learner.max_iterations": 10,
        **PROBING[probing], **({"learner.exploration.scale": scale} if scale is not None else {}),
        **METHODS[method]})
    problem = build_problem(config)
    learner = build_learner(config, problem, build_probing(config, problem))
    start = time.perf_counter()
    while not learner.done:
        learner.step()
    return excess_cost(config, learner.K).tolist(), [str(s) for s in learner.status()], time.perf_counter() - start


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--probing", nargs="+", default=list(PROBING), choices=list(PROBING))
    p.add_argument("--methods", nargs="+", default=DEFAULT_METHODS, choices=list(METHODS))
    p.add_argument("--noise", type=float, default=1e-3)
    p.add_argument("--scale", type=float, default=None)
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--unweighted", action="store_true")
    args = p.parse_args()
    print(f"{'probing':8} {'method':30} {'median':>9} {'max':>9}  excess cost of the {args.episodes} episodes, "
          "statuses, time")
    for probing in args.probing:
        for method in args.methods:
            ways = [False, True] if args.unweighted and "reuse all" in method else [False]
            for unweighted in ways:
                with unweighted_rows(unweighted):
                    excess, status, seconds = run(probing, method, args.noise, args.scale, args.episodes, args.seed)
                label = method + (", unweighted" if unweighted else "")
                print(f"{probing:8} {label:30} {statistics.median(excess):9.3g} {max(excess):9.3g}  "
                      f"{' '.join(f'{e:.2g}' for e in excess)}  {' '.join(status)}  {seconds:.0f} s", flush=True)


@contextlib.contextmanager
def unweighted_rows(on: bool):
    """The kept rows without weights (every row weight 1: ``kept_rows.WEIGHTED`` off)."""
    saved = kept_rows.WEIGHTED
    kept_rows.WEIGHTED = saved and not on
    try:
        yield
    finally:
        kept_rows.WEIGHTED = saved


if __name__ == "__main__":
    main()
