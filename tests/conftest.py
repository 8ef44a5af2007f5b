"""Shared fixtures: random plants with known ground truth, and the paper's problem."""

from __future__ import annotations

import pytest
import torch

import torch_msql as tm

DT = torch.float64


def random_plants(batch: int, n: int, m: int, p: int, radius: float, seed: int) -> tm.LinearPlant:
    """``batch`` random plants with spectral radius ``radius`` (above 1: open-loop unstable)."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(batch, n, n, generator=g, dtype=DT)
    A = A / torch.linalg.eigvals(A).abs().amax(-1).reshape(-1, 1, 1) * radius
    B = torch.randn(batch, n, m, generator=g, dtype=DT)
    C = torch.randn(batch, p, n, generator=g, dtype=DT)
    return tm.LinearPlant(A, B, C)


def sinusoid_reference(p: int, T: float = 1e-3) -> tm.Exosystem:
    """A 50 Hz sinusoid; with p = 2 both its components are references (sin and cos)."""
    exo = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, T)
    if p == 1:
        return exo
    return tm.Exosystem(exo.F, exo.w0, torch.eye(2, dtype=DT))


def learn(problem: tm.TrackingProblem, *, beta=4.0, samples=None, max_iterations=100,
          schedule="window_start", signal="gaussian", scale=0.5, seed=0, tol=1e-10, reuse="auto"):
    nf = problem.nz * (problem.nz + 1) // 2
    settings = tm.LearnerSettings(beta=beta, samples=samples or nf + 10,
                                  max_iterations=max_iterations, tol=tol, schedule=schedule, reuse=reuse)
    probing = tm.Probing(signal, scale, problem.batch, problem.plant.ninputs, seed=seed)
    learner = tm.MultistepQLearner(problem, settings, probing)
    while not learner.done:
        learner.step()
    return learner


def max_abs(a, b):
    return (a - b).abs().flatten(1).amax(-1)


@pytest.fixture
def paper_problem() -> tm.TrackingProblem:
    plant = tm.LinearPlant.ups_inverter()
    ref = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4)
    return tm.TrackingProblem(plant, ref, 0.1, 0.001, 0.009, 2)


@pytest.fixture(autouse=True, scope="session")
def _no_run_figures():
    """Runs in the tests draw no tracking figure unless a test asks for one (logging.figures: true):
    matplotlib's PDF and PNG cost about 2 s a run, which hundreds of runs would pay for nothing.
    The figure's own tests (tests/servo/test_servo_runs.py) set it."""
    from torch_msql.run.config import SCHEMA
    field = SCHEMA.fields["logging"].fields["figures"]
    default, field.default = field.default, False
    yield
    field.default = default


def scipy_window_gain(plant: tm.LinearPlant, exo: tm.Exosystem, q: float, r: float, gamma: float, window: int):
    """K* of episode 0 by scipy's DARE on the augmented state X = [x; w] (SPEC section 2: independent
    of the project's Riccati code), for tracking-error weight ``q`` and input weight ``r`` (single
    input): ``K_X (1, n + q)``, its window form ``K_X M`` (Lemma 1, SPEC section 3), and the
    augmented ``Tm``, ``B1``."""
    import numpy as np
    import scipy.linalg
    from torch_msql.system.reconstruction import reconstruction_matrices
    a, b, c = (M[0].numpy() for M in (plant.A, plant.B, plant.C))
    F, Cr = exo.F[0].numpy(), exo.Cr[0].numpy()
    Tm, B1 = scipy.linalg.block_diag(a, F), np.vstack([b, np.zeros((F.shape[0], b.shape[1]))])
    C1 = np.hstack([c, -Cr])
    Q, R = q * C1.T @ C1, np.array([[r]])
    P = scipy.linalg.solve_discrete_are(gamma ** 0.5 * Tm, gamma ** 0.5 * B1, Q, R)
    K_X = np.linalg.solve(R + gamma * B1.T @ P @ B1, gamma * B1.T @ P @ Tm)
    M = torch.cat(reconstruction_matrices(plant.A, plant.B, plant.C, exo.F, window), -1)[0].numpy()
    return K_X, K_X @ M, Tm, B1
