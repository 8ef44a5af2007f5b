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

Measured (float64, 2 shared cores; status, K error, transitions; value iteration | identify),
before the loop test of safe adoption (commit 4ee0a2c) and after it:

    plant               before                                          after
    dc_motor_speed      held_gain 0.59 30393 | held_gain 4e-16 2400     ok 9e-12 5029 | ok 3e-15 96
    cruise_control      held_gain 0.32 29340 | held_gain 1e-16 2250     ok 1e-11 8610 | ok 2e-15 90
    aircraft_pitch      rank_deficient 5e-3 31073 | ok 5e-7 414         unchanged
    cart_pendulum       ill_conditioned 1 44688 | held_gain 2e-11 3150  ill_conditioned 8e-4 6632 | ok 3e-10 441
    quarter_car         ok 2e-6 6614 | ok 8e-11 198                     unchanged
    thermal             not_converged 1.8 30393 | held_gain 2e-14 2400  ok 6e-10 13513 | ok 3e-14 96
    two_tanks           not_converged 7e-13 30393 | ok 3e-13 96         unchanged
    buck_converter      not_converged 2e-14 30393 | ok 4e-16 96         unchanged
    servo_position      held_gain 0.5 30393 | held_gain 2e-15 2400      ok 3e-13 1576 | ok 2e-15 96
    mass_spring_damper  held_gain 0.9 37064 | held_gain 4e-15 2750      ok 6e-10 6732 | ok 1e-15 110

The settings the remaining statuses name: two_tanks and buck_converter (not_converged, K
already right) end ok at learner.max_iterations 200 (63 and 69 iterations, 42859 and 49068
transitions); quarter_car (ok, 2e-6, a weakly excited direction) at learner.exploration.scale
0.5: ok 5e-8. aircraft_pitch (rank_deficient) and cart_pendulum (ill_conditioned), sampled 100x
and 20x faster than their dynamics: the direction the data lose or excite least is a difference
of consecutive output samples, the message says so and names plant.T; at --set plant.T=0.3 and
0.05 (30x and 5x) both end ok, K 1.3e-9 and 3.2e-10 (8188 and 4603 transitions | identify 1.8e-13
and 5.2e-14 in 138 and 126). From the defaults, more probing (aircraft: scale 0.5-20 leaves rank
35 of 36, K 1e-2 off; cart: 0.5 and 5 leave 1e-3, 50, the probing at u_max, gives 1e-7), 2-4x the
samples, a longer window, 100 iterations, gamma 0.95 or longer restarted pieces do not reach 1e-6.

With --input-scale (the probing 0.05 of Bryson's u_max per input instead of 0.05 of the
reference), value iteration: cart_pendulum ok 3e-5 (13070 transitions), quarter_car ok 3e-5
(worse than 2e-6), aircraft_pitch rank_deficient 1e-2, two_tanks and buck_converter still
not_converged (K 4e-9, 3e-13), the other five ok (2e-10 or better); identify: all ten ok, 2e-7
(aircraft_pitch) or better. The inputs' units are not what limits these five.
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
