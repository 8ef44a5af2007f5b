"""Tracking under the two formulations: the steady-state RMS(e)/RMS(r) of the model-based optimum K*
(lqt at several discounts, servo at gamma 1) on the paper's inverter, and what the learner reaches
under servo at default settings from K = 0 on the inverter and the textbook plants of the tests.

    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/servo_tracking.py [--noise 1e-3]

Printed as Markdown tables (the README's come from here). The learned runs go to a temporary
folder; the K error is max|K - K*| / max|K*| against the error system's Riccati K*; the ratio is
result.json's ``tracking.ratio`` (the true plant under the exported controller, closed form).
With ``--noise``, the same runs with that measurement noise (relative to nothing: in output units).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

import torch_msql as tm
from torch_msql.run.config import apply_overrides, load_config, resolve_config
from torch_msql.run.experiment import run_experiment
from torch_msql.system.tracking import tracking_ratio

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "servo"))
from servo_plants import SERVO_PLANTS, servo_config  # noqa: E402


def optimum_table() -> None:
    plant = tm.LinearPlant.ups_inverter()
    ref = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4)
    print("| the paper's inverter (Q 0.1, R 0.001) | K*'s steady-state RMS(e)/RMS(r) |")
    print("| --- | --- |")
    for gamma in (0.009, 0.5, 0.9, 0.99):
        problem = tm.TrackingProblem(plant, ref, 0.1, 1e-3, gamma, 2)
        print(f"| lqt, gamma {gamma:g} | {float(tracking_ratio(problem, problem.ground_truth().K)[0]):.3g} |")
    from torch_msql.system.servo import servo_problem
    problem = servo_problem(plant, ref, 0.1, 1e-3, 1.0, window=4)
    print(f"| servo, gamma 1 | {float(tracking_ratio(problem, problem.ground_truth().K)[0]):.2g} |")


def learned_table(noise: float) -> None:
    cases = {"inverter (configs/servo.yaml)": load_config(ROOT / "configs" / "servo.yaml")}
    cases.update({name: resolve_config(servo_config(name)) for name in sorted(SERVO_PLANTS)})
    print("\n| plant | status | K error | iterations | transitions | RMS(e)/RMS(r), learned K |"
          + (f" (measurement noise {noise:g})" if noise else ""))
    print("| --- | --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as root:
        for name, cfg in cases.items():
            cfg = apply_overrides(cfg, {"logging.figures": False, "logging.tensorboard": False,
                                        "logging.progress": "never", "noise.measurement": noise})
            res = run_experiment(cfg, root=root, echo=False)
            K, K_star = np.asarray(res["K"][0]), np.asarray(res["K_star"][0])
            err = np.abs(K - K_star).max() / np.abs(K_star).max()
            ratio = res["tracking"]["ratio"][0]
            print(f"| {name} | {res['status'][0]} | {err:.2g} | {res['iterations'][0]} | {res['transitions'][0]} | "
                  f"{'inf' if ratio is None else f'{ratio:.2g}'} |", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--noise", type=float, default=0.0)
    args = p.parse_args()
    optimum_table()
    learned_table(args.noise)


if __name__ == "__main__":
    main()
