"""Benchmark: one learner iteration against its floor, the bare batched least squares and rank
check of the same size, measured side by side in one process; scaling in the batch and in the
plant order.

    OMP_NUM_THREADS=1 python benchmarks/bench_scaling.py [--batches 1 16 256 4096] [--orders 2 4 6 8]
        [--order-batches 256] [--iterations 3] [--fused [BATCH ...]]

Batch: the paper's inverter (n 2, l 7, 28 features, 30 rows), Ro spread over 40..60 ohm,
gamma 0.5. Order: random stable plants (spectral radius 0.9, seed 0) of order n with m = p = 1
(n 2-8: l = 2n + 3) and MIMO ones with m = p = 2 (window ceil(n / 2)), a 50 Hz reference,
gamma 0.5, rows = features + 10, Gaussian probing. Per setting: CPU seconds per iteration of
``MultistepQLearner.step`` (the first ``--iterations`` iterations, every episode still active:
data collection, targets, invariants, least squares, rank, status bookkeeping), and of the floor,
one ``torch.linalg.lstsq(A, b, driver="gels")`` on ``A (batch, rows, features)`` (issue 21's
floor), and beside it gels plus ``torch.linalg.svdvals(A)`` (the rank check the learner made
before it bracketed cond from its QR), and the ratios. Larger batches (up to 16,384 and beyond) by ``--batches``.
``--fused``: only the window_start data collection, fused simulator against the general step,
at the batches given (the measurement behind learning.rollouts.FUSED_MAX_BATCH).
``--bracket``: instead, per setting, the step with rank and cond bracketed from a QR
(``learning.lstsq``, ``estimate_cond``, the default) against the same step computing every
singular value, alternated twice in one process. ``--profile``: a cProfile of the inverter's
step at the first of ``--batches`` (the package's functions, by cumulative time).
"""

from __future__ import annotations

import argparse
import math
import time

import torch

import torch_msql as tm
from torch_msql.learning.features import num_features


def cpu(fn, repeat: int = 1) -> float:
    """Least CPU seconds of ``repeat`` calls (after one warm-up)."""
    fn()
    best = math.inf
    for _ in range(repeat):
        start = time.process_time()
        fn()
        best = min(best, time.process_time() - start)
    return best


def inverter(batch: int) -> tm.TrackingProblem:
    Ro = torch.linspace(40.0, 60.0, batch).tolist() if batch > 1 else [50.0]
    plant = tm.LinearPlant.ups_inverter(Ro=Ro)
    return tm.TrackingProblem(plant, tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4), 0.1, 0.001, 0.5, 2)


def random_problem(batch: int, n: int, m: int, p: int) -> tm.TrackingProblem:
    g = torch.Generator().manual_seed(0)
    A = torch.randn(batch, n, n, generator=g, dtype=torch.float64)
    A = 0.9 * A / torch.linalg.eigvals(A).abs().amax(-1).reshape(-1, 1, 1)
    plant = tm.LinearPlant(A, torch.randn(batch, n, m, generator=g, dtype=torch.float64),
                           torch.randn(batch, p, n, generator=g, dtype=torch.float64))
    ref = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-3)
    if p > 1:
        ref = tm.Exosystem(ref.F, ref.w0, torch.eye(2, dtype=torch.float64)[:p])
    return tm.TrackingProblem(plant, ref, 1.0, 0.1, 0.5, -(-n // p))


def per_iteration(problem: tm.TrackingProblem, rows: int, iterations: int, signal: str, scale: float) -> float:
    probing = tm.Probing(signal, scale, problem.batch, problem.plant.ninputs, seed=0)
    learner = tm.MultistepQLearner(problem, tm.LearnerSettings(samples=rows, max_iterations=1000), probing)
    start = time.process_time()
    for _ in range(iterations):
        learner.step()
    return (time.process_time() - start) / iterations


def floor(batch: int, rows: int, f: int) -> tuple[float, float]:
    """The least CPU seconds of the bare batched gels, and of gels + svdvals, on random systems
    of this size (of 5 calls where one takes under 0.2 s, else of 1: a floor is the best time it
    can take; random data cost what the learner's own do, measured on order 8 and the inverter)."""
    g = torch.Generator().manual_seed(1)
    A = torch.randn(batch, rows, f, generator=g, dtype=torch.float64)
    b = torch.randn(batch, rows, 1, generator=g, dtype=torch.float64)

    def best(work) -> float:
        once = cpu(work)
        return min(once, cpu(work, 4)) if once < 0.2 else once
    gels = lambda: torch.linalg.lstsq(A, b, driver="gels")  # noqa: E731
    return best(gels), best(lambda: (gels(), torch.linalg.svdvals(A)))


def collect_time(B: int, fused: bool, repeat: int = 3) -> float:
    """CPU seconds of one window_start collection (30 rows, N_j 9, segments of 7) on the inverter."""
    from torch_msql.learning import rollouts
    problem = inverter(B)
    K = 0.5 * problem.ground_truth().K
    real = rollouts._fusable
    rollouts._fusable = (lambda p: True) if fused else (lambda p: False)
    try:
        probing = tm.Probing("paper", 0.001, B, 1, seed=0)
        state, k = rollouts.warm_up(problem, problem.initial_state(), 0, probing)
        return cpu(lambda: rollouts.collect("window_start", problem, state, k, K, probing, 30, 9, segment=7), repeat)
    finally:
        rollouts._fusable = real


def line(label: str, batch: int, rows: int, f: int, t: float, floors: tuple[float, float]) -> str:
    gels, with_svd = floors
    return (f"{label:>18s} {batch:7d} {rows:5d} {f:5d} {1e3 * t:11.2f} {1e3 * gels:9.2f} {t / gels:7.2f} "
            f"{1e3 * with_svd:13.2f} {t / with_svd:7.2f}")


def settings(args):
    """(label, problem factory, rows, probing signal, scale) of every setting asked for."""
    out = [(f"inverter n 2 {B}", lambda B=B: inverter(B), 30, "paper", 0.001) for B in args.batches]
    for B in args.order_batches:
        for n in args.orders:
            for m in (1, 2):
                f = num_features(random_problem(1, n, m, m).nz)
                out.append((f"n {n} m {m} p {m} {B}", lambda B=B, n=n, m=m: random_problem(B, n, m, m), f + 10,
                            "gaussian", 0.5))
    return out


def bracket_table(args) -> None:
    from torch_msql.learning.value_iteration import MultistepQLearner
    bracketed = MultistepQLearner.estimates_cond
    print(f"{'plant, batch':>22s} {'every SVD ms':>13s} {'bracket ms':>11s} {'every SVD ms':>13s} "
          f"{'bracket ms':>11s} {'speed-up':>9s}")
    try:
        for label, make, rows, signal, scale in settings(args):
            times = []
            for _ in range(2):
                for on in (False, True):
                    MultistepQLearner.estimates_cond = bracketed if on else (lambda self: False)
                    times.append(per_iteration(make(), rows, args.iterations, signal, scale))
            svd, est = times[0] + times[2], times[1] + times[3]
            print(f"{label:>22s} " + " ".join(f"{1e3 * t:{w}.1f}" for t, w in zip(times, (13, 11, 13, 11)))
                  + f" {svd / est:9.2f}", flush=True)
    finally:
        MultistepQLearner.estimates_cond = bracketed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 16, 256, 4096])
    ap.add_argument("--orders", type=int, nargs="+", default=[2, 4, 6, 8])
    ap.add_argument("--order-batches", type=int, nargs="+", default=[256])
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--bracket", action="store_true", help="the step with cond bracketed against every SVD")
    ap.add_argument("--profile", action="store_true", help="where the inverter's step spends its time")
    ap.add_argument("--fused", type=int, nargs="*", default=None,
                    help="batches at which to time data collection fused against step by step, and stop")
    args = ap.parse_args()
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, CPU seconds")
    if args.fused is not None:
        print(f"{'batch':>7s} {'fused ms':>9s} {'general ms':>11s} {'general / fused':>16s}")
        for B in args.fused or [64, 256, 512, 1024, 4096]:
            a, b = collect_time(B, True), collect_time(B, False)
            print(f"{B:7d} {1e3 * a:9.2f} {1e3 * b:11.2f} {b / a:16.2f}")
        return
    if args.bracket:
        bracket_table(args)
        return
    if args.profile:
        import cProfile
        import pstats
        B = args.batches[0]
        profiler = cProfile.Profile()
        profiler.runcall(per_iteration, inverter(B), 30, args.iterations, "paper", 0.001)
        print(f"inverter, {B} episodes, {args.iterations} steps (the first one's set-up included)")
        pstats.Stats(profiler).sort_stats("cumulative").print_stats(r"torch_msql|linalg|geqrf", 30)
        return
    head = (f"{'plant':>18s} {'batch':>7s} {'rows':>5s} {'f':>5s} {'ms/iter':>11s} {'gels ms':>9s} {'ratio':>7s} "
            f"{'gels+svd ms':>13s} {'ratio':>7s}")
    print(head)
    for B in args.batches:
        problem = inverter(B)
        f = num_features(problem.nz)
        t = per_iteration(problem, 30, args.iterations, "paper", 0.001)
        print(line("inverter n 2", B, 30, f, t, floor(B, 30, f)))
    for B in args.order_batches:
        for n in args.orders:
            for m in (1, 2):
                problem = random_problem(B, n, m, m)
                f = num_features(problem.nz)
                t = per_iteration(problem, f + 10, args.iterations, "gaussian", 0.5)
                print(line(f"n {n} m {m} p {m}", B, f + 10, f, t, floor(B, f + 10, f)))


if __name__ == "__main__":
    main()
