"""Issue 9, data side: the cases a new user met, measured against the Riccati truth.

    PYTHONPATH=$PWD OMP_NUM_THREADS=1 python benchmarks/data_cases.py [CASE ...]

Cases: amp311 (paper_gamma09 at 1 V and 311 V), decay09 (F = 0.9, gamma 0.8), decay05 (F = 0.5,
gamma 1), constant (F = I, gamma 0.8), unstable6 / unstable8 (open-loop radius 1.15, from K = 0).
Prints per case: status, max|K - K*| / max|K*|, max|H - H*| / max|H*|, the last cond.
"""

from __future__ import annotations

import sys
import warnings

import torch

from torch_msql.run.build import build_learner, build_problem
from torch_msql.run.config import apply_overrides, load_config, resolve_config


def seeded_plant(n: int, radius: float, seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(n, n, generator=g, dtype=torch.float64)
    A = A / torch.linalg.eigvals(A).abs().max() * radius
    B = torch.randn(n, 1, generator=g, dtype=torch.float64)
    C = torch.randn(1, n, generator=g, dtype=torch.float64)
    return {"kind": "state_space", "A": A.tolist(), "B": B.tolist(), "C": C.tolist()}


def generic(plant: dict, F, w0, Cr, gamma: float, window: int, **learner) -> dict:
    q = len(F)
    l = window * 2 + q + 1
    nf = l * (l + 1) // 2
    return resolve_config({
        "plant": plant, "reference": {"kind": "exosystem", "F": F, "w0": w0, "Cr": Cr},
        "cost": {"Q": 1.0, "R": 1.0, "gamma": gamma},
        "learner": {"window": window, "samples": nf + 10, "max_iterations": 100,
                    "exploration": {"signal": "gaussian", "scale": 0.05}, **learner},
        "logging": {"tensorboard": False, "progress": "never"}})


def sine():
    import math
    c, s = math.cos(0.1), math.sin(0.1)
    return [[c, s], [-s, c]], [0.0, 1.0], [[1.0, 0.0]]


def cases() -> dict:
    stable2 = {"kind": "state_space", "A": [[0.8, 0.3], [-0.2, 0.6]], "B": [[0.0], [1.0]],
               "C": [[1.0, 0.0]]}
    paper09 = load_config("configs/paper_gamma09.yaml")
    out = {
        "amp1": paper09,
        "amp311": apply_overrides(paper09, {"reference.amplitude": 311.0}),
        "decay09": generic(stable2, [[0.9]], [1.0], [[1.0]], 0.8, 2),
        "decay05": generic(stable2, [[0.5]], [1.0], [[1.0]], 1.0, 2),
        "constant": generic(stable2, [[1.0]], [1.0], [[1.0]], 0.8, 2),
    }
    for n in (6, 8):
        F, w0, Cr = sine()
        out[f"unstable{n}"] = generic(seeded_plant(n, 1.15, n), F, w0, Cr, 0.8, n)
    return out


def measure(config: dict) -> str:
    problem = build_problem(config)
    truth = problem.ground_truth()
    learner = build_learner(config, problem)
    cond = float("nan")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        while not learner.done:
            info = learner.step()
            cond = float(info.cond[0])
    dK = float((learner.K - truth.K).abs().max() / truth.K.abs().max())
    dH = float((learner.H - truth.H).abs().max() / truth.H.abs().max())
    return (f"status {learner.status()[0]:15s} it {int(learner.iterations[0]):3d}  "
            f"K rel {dK:.2e}  H rel {dH:.2e}  cond {cond:.1e}")


if __name__ == "__main__":
    chosen = sys.argv[1:] or list(cases())
    all_cases = cases()
    for name in chosen:
        try:
            print(f"{name:10s} {measure(all_cases[name])}", flush=True)
        except Exception as exc:                      # the failure is the measurement
            print(f"{name:10s} {type(exc).__name__}: {exc}", flush=True)
