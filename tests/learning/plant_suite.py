"""A random-plant suite for value iteration, checked against the model-based Riccati truth.

Used by tests/learning/test_random_plants.py and benchmarks/random_plants.py (which also runs it
against an earlier commit of the package). Only the package's public API is used, so the same
code runs against older versions.

Plants: n 2-8, m and p 1-3, random (A, B, C) scaled to a spectral radius (stable: 0.5-0.95,
open-loop unstable: 1.02-1.15), kept only when (A, B) and (A, C) are well conditioned
(controllability and observability matrices of condition number below 1e6: the problem the
learner gets is well posed); references constant (q = 1), one harmonic (q = 2) or two harmonics
(q = 4) with random output maps; gamma in 0.5-0.99; Q = I, R = 0.1 I; kept only when the optimal
gain K* stabilizes the plant (a discounted optimum need not: it only needs sqrt(gamma) radius < 1,
and a learner cannot run such a policy on the plant). Documented settings:
window N = ceil(n / p) (the observability index of a generic plant; pN > n when p does not
divide n, a redundant window), gaussian probing 0.05, samples = features + 10, window_start,
beta 4, from K^0 = 0 and H^0 = 0.

K is compared with K* on the window vectors zp the loop can produce: with a redundant window
(pN > n) the outputs in zp are a fixed linear function of x[k-N] and the inputs, so K is unique
only up to gains that vanish on that subspace (the truth picks one of them through W_N^+); the
error is ``max|(K - K*) P| / max|K*|`` with P the orthogonal projector onto that subspace (P = I
when pN = n).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch

import torch_msql as tm
from torch_msql.system.evaluation import closed_loop_radius

DT = torch.float64
GAMMAS = (0.5, 0.8, 0.9, 0.95, 0.99)
REFERENCES = ("constant", "harmonic", "two_harmonics")


@dataclass
class Case:
    """One plant of the suite: its class labels and the problem (batch 1)."""

    n: int
    m: int
    p: int
    unstable: bool
    reference: str
    gamma: float
    problem: tm.TrackingProblem

    @property
    def first_growth(self) -> float:
        """How much the open loop (K^0 = 0) can grow over the first iteration's behaviour
        trajectory (warm-up plus samples steps): spectral radius to that power."""
        l = self.problem.nz
        steps = self.problem.window + l * (l + 1) // 2 + 10
        return float(torch.linalg.eigvals(self.problem.plant.A[0]).abs().max()) ** steps

    @property
    def long_first_trajectory(self) -> bool:
        """Open-loop unstable and growing past the learner's divergence bound (1e6) over the first
        behaviour trajectory: value iteration from K^0 = 0 needs shorter, restarted behaviour
        trajectories for these (the data side of issue 9)."""
        return self.first_growth > 1e6

    @property
    def hard_from_zero_gain(self) -> bool:
        """The class that one long behaviour trajectory under K^0 = 0 could not learn (it grows
        by up to 1e14 before the first solve): open-loop unstable plants of order 6-8, and
        unstable plants that outgrow the divergence bound over the first trajectory. Short
        restarted behaviour pieces (``learner.exploration.segment``) are what makes it learnable."""
        return self.unstable and (self.n >= 6 or self.long_first_trajectory)

    @property
    def label(self) -> str:
        return (f"n{self.n} m{self.m} p{self.p} {'unstable' if self.unstable else 'stable'} "
                f"{self.reference} gamma {self.gamma}")


def _cond(M: torch.Tensor) -> float:
    s = torch.linalg.svdvals(M)
    return float(s[0] / s[-1]) if float(s[-1]) > 0 else math.inf


def _plant(n, m, p, unstable, g):
    while True:
        A = torch.randn(n, n, generator=g, dtype=DT)
        radius = (1.02 + 0.13 * torch.rand(1, generator=g, dtype=DT)) if unstable \
            else (0.5 + 0.45 * torch.rand(1, generator=g, dtype=DT))
        A = A / torch.linalg.eigvals(A).abs().max() * radius
        B = torch.randn(n, m, generator=g, dtype=DT)
        C = torch.randn(p, n, generator=g, dtype=DT)
        ctrb = torch.cat([torch.linalg.matrix_power(A, k) @ B for k in range(n)], 1)
        obsv = torch.cat([C @ torch.linalg.matrix_power(A, k) for k in range(n)], 0)
        if _cond(ctrb) < 1e6 and _cond(obsv) < 1e6:
            return tm.LinearPlant(A.unsqueeze(0), B.unsqueeze(0), C.unsqueeze(0))


def _rotation(angle: float) -> list[list[float]]:
    c, s = math.cos(angle), math.sin(angle)
    return [[c, s], [-s, c]]


def _reference(kind, p, g) -> tm.Exosystem:
    if kind == "constant":
        F, w0 = torch.eye(1, dtype=DT), torch.ones(1, dtype=DT)
    else:
        count = 1 if kind == "harmonic" else 2
        angles = (0.05 + 0.95 * torch.rand(count, generator=g, dtype=DT)).tolist()
        F = torch.block_diag(*[torch.tensor(_rotation(a), dtype=DT) for a in angles])
        w0 = torch.tensor([0.0, 1.0, 0.0, 0.5][:2 * count], dtype=DT)
    Cr = torch.randn(p, F.shape[0], generator=g, dtype=DT)
    return tm.Exosystem(F.unsqueeze(0), w0.unsqueeze(0), Cr.unsqueeze(0))


def make_cases(count: int, seed: int = 2026, orders=range(2, 9)) -> list[Case]:
    """``count`` plants cycling through the classes (order, stability, reference), with random
    m, p, gamma and matrices; plants whose discounted Riccati problem has no solution are
    replaced by the next draw."""
    g = torch.Generator().manual_seed(seed)
    cases, orders, i = [], list(orders), 0
    while len(cases) < count:
        n = orders[i % len(orders)]
        unstable = (i // len(orders)) % 2 == 1
        reference = REFERENCES[(i // (2 * len(orders))) % len(REFERENCES)]
        i += 1
        m = int(torch.randint(1, 4, (1,), generator=g))
        p = int(torch.randint(1, 4, (1,), generator=g))
        gamma = GAMMAS[int(torch.randint(0, len(GAMMAS), (1,), generator=g))]
        plant = _plant(n, m, p, unstable, g)
        exo = _reference(reference, p, g)
        window = math.ceil(n / p)
        problem = tm.TrackingProblem(plant, exo, 1.0, 0.1, gamma, window)
        try:
            truth = problem.ground_truth()
        except Exception:          # no stabilizing solution of the discounted ARE: not a case
            continue
        if not float(closed_loop_radius(problem, truth.K)[0]) < 1.0:
            continue
        cases.append(Case(n, m, p, unstable, reference, gamma, problem))
    return cases


def reachable_projector(problem: tm.TrackingProblem) -> torch.Tensor:
    """``(nzp, nzp)`` orthogonal projector onto the window vectors the loop can produce,
    ``zp = [ubar; W_N x[k-N] + D_N ubar; w[k-N]]`` (model-based, for judging K only)."""
    A, B, C = problem.plant.A[0], problem.plant.B[0], problem.plant.C[0]
    N, (n, m), p, q = problem.window, B.shape, C.shape[0], problem.exo.nstates
    W = torch.cat([C @ torch.linalg.matrix_power(A, N - 1 - i) for i in range(N)], 0)   # y[k-1] first
    D = torch.zeros(N * p, N * m, dtype=DT)
    for i in range(N):                     # y[k-1-i] depends on u[k-1-j] for j > i
        for j in range(i + 1, N):
            D[i * p:(i + 1) * p, j * m:(j + 1) * m] = C @ torch.linalg.matrix_power(A, j - i - 1) @ B
    Mmap = torch.zeros(N * m + N * p + q, N * m + n + q, dtype=DT)
    Mmap[:N * m, :N * m] = torch.eye(N * m, dtype=DT)
    Mmap[N * m:N * m + N * p, :N * m] = D
    Mmap[N * m:N * m + N * p, N * m:N * m + n] = W
    Mmap[N * m + N * p:, N * m + n:] = torch.eye(q, dtype=DT)
    U, s, _ = torch.linalg.svd(Mmap, full_matrices=False)
    U = U[:, s > 1e-10 * s[0]]
    return U @ U.T


def relative_K_error(problem: tm.TrackingProblem, K: torch.Tensor, K_star: torch.Tensor) -> float:
    """``max|(K - K*) P| / max|K*|`` for one episode (P: :func:`reachable_projector`)."""
    P = reachable_projector(problem)
    diff = (K[0] - K_star[0]) @ P
    value = float(diff.abs().max() / K_star[0].abs().max())
    return value if math.isfinite(value) else math.inf


def run_case(case: Case, *, dtype=DT, max_iterations: int = 100, **settings) -> dict:
    """Learn one case at the documented settings (``settings`` override LearnerSettings
    fields); returns its status, message, iterations and relative K error against the truth."""
    problem = case.problem
    truth = problem.ground_truth()
    if dtype != DT:
        problem = copy.deepcopy(problem).to(dtype)
    l = problem.nz
    st = tm.LearnerSettings(samples=l * (l + 1) // 2 + 10, max_iterations=max_iterations, **settings)
    probing = tm.Probing("gaussian", 0.05, 1, problem.plant.ninputs, seed=0, dtype=dtype)
    learner = tm.MultistepQLearner(problem, st, probing)
    while not learner.done:
        learner.step()
    detail = learner.status_details()[0]
    return {"case": case, "status": str(detail["status"]), "message": detail["message"],
            "iterations": int(learner.iterations[0]),
            "K_error": relative_K_error(case.problem, learner.K.to(DT), truth.K),
            "undetermined": detail.get("undetermined_directions", []),
            "K": learner.K.to(DT).flatten().tolist(), "cond": detail.get("cond")}
