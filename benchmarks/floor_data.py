"""Check behind the floor of benchmarks/bench_scaling.py: the bare gels + svdvals cost the same on
the learner's own equilibrated systems as on random ones of the same size (LAPACK's iterations
could depend on the singular values), in one process, side by side.

    OMP_NUM_THREADS=1 python benchmarks/floor_data.py [--plant n8] [--batch 512]

``--plant``: ``inverter`` (30 rows, the paper's probing) or ``nK`` (a random stable SISO plant of
order K, rows = features + 10, gaussian probing, as bench_scaling). The system is the one the
learner's second iteration solves (captured from its svdvals call). Prints the CPU seconds of
each call on both systems and the count of subnormal entries (which would slow any of them).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_scaling import cpu, inverter, random_problem  # noqa: E402

import torch_msql as tm  # noqa: E402
from torch_msql.learning import lstsq  # noqa: E402
from torch_msql.learning.features import num_features  # noqa: E402


def learner_system(plant: str, batch: int) -> torch.Tensor:
    if plant == "inverter":
        problem, rows, signal, scale = inverter(batch), 30, "paper", 0.001
    else:
        problem = random_problem(batch, int(plant[1:]), 1, 1)
        rows, signal, scale = num_features(problem.nz) + 10, "gaussian", 0.5
    f = num_features(problem.nz)
    probing = tm.Probing(signal, scale, problem.batch, problem.plant.ninputs, seed=0)
    learner = tm.MultistepQLearner(problem, tm.LearnerSettings(samples=rows, max_iterations=1000), probing)
    learner.step()
    seen, real = {}, lstsq.torch.linalg.svdvals

    def spy(A):
        if A.shape[-1] == f:
            seen["A"] = A.clone()
        return real(A)

    lstsq.torch.linalg.svdvals = spy
    try:
        learner.step()
    finally:
        lstsq.torch.linalg.svdvals = real
    return seen["A"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--plant", default="n8")
    ap.add_argument("--batch", type=int, default=512)
    args = ap.parse_args()
    A = learner_system(args.plant, args.batch)
    b = torch.randn(A.shape[0], A.shape[1], 1, dtype=A.dtype, generator=torch.Generator().manual_seed(2))
    R = torch.randn(*A.shape, dtype=A.dtype, generator=torch.Generator().manual_seed(3))
    tiny = torch.finfo(A.dtype).tiny
    print(f"torch {torch.__version__}, {args.plant}, systems {tuple(A.shape)}, CPU seconds (least of 3)")
    for name, M in (("learner's", A), ("random", R)):
        gels = cpu(lambda: torch.linalg.lstsq(M, b, driver="gels"), 3)
        svd = cpu(lambda: torch.linalg.svdvals(M), 3)
        subnormal = int(((M != 0) & (M.abs() < tiny)).sum())
        print(f"  {name:>9s}: gels {gels:.4f}  svdvals {svd:.4f}  subnormal entries {subnormal}")


if __name__ == "__main__":
    main()
