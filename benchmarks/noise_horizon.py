"""Multistep targets under measurement noise: the K error of one Bellman solve of N_j steps from
H* and K* (noise-free its result is H*), least squares against instrumental variables.

    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/noise_horizon.py [--level 1e-2] [--rows 1000]

Every step of an N_j-step window adds measured noise to the target (the branch's actions
-K zp carry it, the cost e'Qe carries it, and z[k + N_j] carries it). Printed: the median over five
noise draws of max|K - K*| / max|K*| for N_j = 1, 5, 10 on the noise study's two plants.
"""

from __future__ import annotations

import argparse

from torch_msql.studies.noise_study import estimator_errors, plant_config


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--level", type=float, default=1e-2)
    p.add_argument("--rows", type=int, default=1000)
    args = p.parse_args()
    print(f"noise {args.level:g}, {args.rows} rows, median of 5 draws\n")
    print("| plant | N_j | lstsq | iv |")
    print("| --- | --- | --- | --- |")
    for plant in ("paper_gamma09", "unstable"):
        config = plant_config(plant)
        for horizon in (1, 5, 10):
            cells = [estimator_errors(config, plant, est, args.rows, args.level, 5, horizon=horizon)["median"]
                     for est in ("lstsq", "iv")]
            print(f"| {plant} | {horizon} | {cells[0]:.1e} | {cells[1]:.1e} |", flush=True)


if __name__ == "__main__":
    main()
