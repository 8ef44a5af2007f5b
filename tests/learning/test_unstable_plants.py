"""Open-loop unstable plants of order 6 and 8 learn from K = 0 (short restarted behaviours)."""

import pytest
import torch

import torch_msql as tm
from conftest import random_plants, sinusoid_reference


def _learn(n: int, seed: int, max_iterations: int, **settings):
    """Four seeded SISO plants of order n, open-loop spectral radius 1.15, one 50 Hz sinusoid,
    gamma 0.8, window N = n, samples = unknowns + 10, gaussian probing 0.05, K^0 = 0, H^0 = 0."""
    plants = random_plants(4, n, 1, 1, 1.15, seed=seed)
    problem = tm.TrackingProblem(plants, sinusoid_reference(1), 1.0, 1.0, 0.8, n)
    nf = problem.nz * (problem.nz + 1) // 2
    learner = tm.MultistepQLearner(
        problem, tm.LearnerSettings(samples=nf + 10, max_iterations=max_iterations, **settings),
        tm.Probing("gaussian", 0.05, 4, 1, seed=0))
    while not learner.done:
        learner.step()
    truth = problem.ground_truth()
    error = (learner.K - truth.K).abs().flatten(1).amax(-1) / truth.K.abs().flatten(1).amax(-1)
    return learner, error


def test_order_6_learns_from_zero_gain():
    learner, error = _learn(6, seed=6, max_iterations=60)
    assert learner.status() == ["ok"] * 4
    assert (error < 1e-6).all(), error


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_one_behaviour_trajectory_of_all_rows_diverges():
    """The cause: under K = 0 one trajectory of all 38 rows grows by about 1.15^40."""
    learner, _ = _learn(6, seed=6, max_iterations=3, segment=0)
    assert learner.status() == ["diverged"] * 4


@pytest.mark.slow
def test_order_8_learns_from_zero_gain():
    """Seeds where an intermediate gain has closed-loop radius 1.47 (episode 0): with segments
    of 2 l rows that episode diverged at iteration 5. The rank cut-off is set below the default
    1e-10, which cuts weakly excited but real directions of these 190-unknown systems (the
    numerics side of issue 9); the data themselves determine K to 1e-6, or to the resolution
    eps cond of the episode's least squares where that is coarser (cond up to 4e10 here)."""
    learner, error = _learn(8, seed=18, max_iterations=25, rank_rtol=1e-13)
    assert not any(s in ("diverged", "non_finite") for s in learner.status())
    cond = torch.tensor([d["cond"] for d in learner.status_details()], dtype=torch.float64)
    assert (error < torch.clamp(torch.finfo(torch.float64).eps * cond, min=1e-6)).all(), error
