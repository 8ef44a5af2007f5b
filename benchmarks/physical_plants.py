"""Physical plants at default settings, as a new user would run them (issue 20).

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/physical_plants.py [--methods value_iteration,identify]
        [--plants cruise_control,...] [--set KEY=VALUE ...] [--json OUT]

Runs each plant of :mod:`torch_msql.studies.physical_plants` from K = 0 through
``run_experiment`` (the command line's own path: config, checks, learner, result.json) once per
learner method on the same data budget (the config's samples and max_iterations), and prints
per plant and method: status, the relative gain error ``max|K - K*| / max|K*|`` against the
Riccati K* (``problem.ground_truth()``), the excess cost J(K)/J(K*) - 1, the transitions (plant
steps) used and the iterations. ``--set`` applies to every plant (for example
``learner.exploration.relative=false``).

Measured on 2026-12-22 (float64, 2 shared cores; status, K error, transitions; value iteration
| identify), lqt and ``--set cost.formulation=servo``:

    plant               lqt                                            servo
    dc_motor_speed      ok 8e-12 1934 | ok 1e-15 96                     ok 5e-11 1543 | ok 2e-15 98
    cruise_control      ok 1e-11 6390 | ok 1e-16 90                     ok 2e-11 1529 | ok 9e-16 94
    aircraft_pitch      rank_deficient 6e-3 18952 | ok 2e-7 828         rank_deficient 4.5 4905 | ill_cond. 2e-5 534
    cart_pendulum       ill_conditioned 4e-3 6632 | ok 9e-11 315        refused: p = 2 outputs, m = 1 input
    quarter_car         ok 4e-7 7558 | ok 3e-11 297                     ok 3e-5 4736 | not_converged 9e-9 5850
    thermal             ok 3e-9 14911 | ok 6e-14 96                     ok 2e-6 1892 | ok 3e-14 147
    two_tanks           ok 2e-10 15641 | ok 3e-13 96                    ok 3e-11 6991 | ok 2e-12 98
    buck_converter      ok 1e-14 1934 | ok 1e-15 96                     ok 2e-13 1892 | ok 6e-15 98
    servo_position      ok 2e-12 1576 | ok 7e-16 96                     ok 9e-11 1543 | ok 5e-15 98
    mass_spring_damper  ok 5e-10 6732 | ok 2e-14 110                    ill_conditioned 1e-6 4156 | ok 8e-12 178

Value iteration uses 16x (dc motor, servo position) to 160x (two tanks) identify's transitions
under lqt. With ``--set learner.beta=0 --set learner.reuse=all`` (one-step rows kept, swept to
their fixed point) seven plants end ok within 1e-6 in 96-220 transitions, 1-2x identify's.

Where the statuses fall short they name the setting that fixes it (tests/studies/
test_physical_plants.py applies it): lqt aircraft_pitch and cart_pendulum, sampled 100x and 20x
faster than their dynamics, name plant.T (0.3 and 0.05 s: ok 1.3e-9 and 3.2e-10); lqt quarter_car
names learner.exploration.scale (0.5: ok 5e-8); servo thermal and quarter_car name
learner.exploration.scale (0.5: 1.2e-8; 2: 6.9e-7), servo mass_spring_damper and aircraft_pitch
name plant.T (0.05: 6.7e-10; 0.3: 6.1e-10). Before the stopping rule left H's reference block
out (2026-12-22), two_tanks and buck_converter ended not_converged with K already right. Before
the loop test of safe adoption (commit 4ee0a2c) six of these ended held_gain (K 0.3-0.9 off).

With --input-scale (the probing 0.05 of Bryson's u_max per input instead of 0.05 of the
reference), value iteration: cart_pendulum ok 1e-3, quarter_car ok 3e-5 (worse), aircraft_pitch
rank_deficient 1e-2, two_tanks not_converged (2e-8), the other six ok (4e-10 or better): the
inputs' units are not what limits these plants.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torch_msql.run.config import parse_override  # noqa: E402
from torch_msql.run.experiment import run_experiment  # noqa: E402
from torch_msql.studies import physical_plants  # noqa: E402


def relative_k_error(result: dict) -> float:
    """max|K - K*| / max|K*| of episode 0 of a result.json dict."""
    import numpy as np
    K, K_star = np.array(result["K"][0], dtype=float), np.array(result["K_star"][0], dtype=float)
    return float(np.abs(K - K_star).max() / np.abs(K_star).max())


def measure(name: str, method: str, overrides: dict, root: Path) -> dict:
    """One run of plant ``name`` with ``learner.method`` ``method``; the table's numbers."""
    config = physical_plants.config(name, {"learner.method": method, **overrides})
    start = time.perf_counter()
    result = run_experiment(config, root=root, echo=False)
    detail = result["status_detail"][0]
    excess = result["excess_cost"][0] if result["excess_cost"] is not None else None
    return {"plant": name, "method": method, "status": result["status"][0],
            "K_error": relative_k_error(result), "excess_cost": excess,
            "transitions": int(result["transitions"][0]), "iterations": int(result["iterations"][0]),
            "seconds": time.perf_counter() - start, "message": detail["message"]}


def _fmt(v) -> str:
    return "inf" if v is None else f"{v:.2g}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--methods", default="value_iteration,identify")
    ap.add_argument("--plants", default=",".join(physical_plants.names()))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", type=Path, help="write the rows as JSON here")
    ap.add_argument("--messages", action="store_true", help="print each run's status message")
    ap.add_argument("--input-scale", action="store_true", help="probe each plant at its input's natural "
                    "size (learner.exploration.input_scale: Bryson's u_max, 1 / sqrt(R))")
    args = ap.parse_args(argv)
    overrides = dict(parse_override(s) for s in args.set)
    rows = []
    print(f"{'plant':20s} {'method':16s} {'status':16s} {'K err':>8s} {'excess':>8s} {'trans':>7s} "
          f"{'iters':>5s} {'s':>5s}")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.plants.split(","):
            for method in args.methods.split(","):
                extra = {"learner.exploration.input_scale": physical_plants.PLANTS[name].R ** -0.5} \
                    if args.input_scale else {}
                row = measure(name, method, {**overrides, **extra}, Path(tmp))
                rows.append(row)
                print(f"{name:20s} {method:16s} {row['status']:16s} {row['K_error']:8.2g} "
                      f"{_fmt(row['excess_cost']):>8s} {row['transitions']:7d} {row['iterations']:5d} "
                      f"{row['seconds']:5.1f}", flush=True)
                if args.messages:
                    print("    " + row["message"])
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
