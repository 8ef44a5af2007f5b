"""Autograd through the torch plant: the discounted closed-loop cost as a function of K."""

import torch

import torch_msql as tm
from conftest import DT
from torch_msql.system.evaluation import discounted_cost


def _problem():
    plant = tm.LinearPlant.ups_inverter(Ro=[45.0, 55.0])
    ref = tm.Exosystem.sinusoid(50.0, 1.0, 0.3, 1e-4)
    x0 = torch.tensor([[0.2, -0.1], [-0.3, 0.05]], dtype=DT)     # consistent history from warm_start
    return tm.TrackingProblem(plant, ref, 0.1, 0.001, 0.5, 2, x0=x0)


def test_gradient_matches_finite_differences():
    problem = _problem()
    K = problem.ground_truth().K + 0.05 * torch.randn(2, 1, 6, generator=torch.Generator().manual_seed(0),
                                                        dtype=DT)
    K.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda K: discounted_cost(problem, K, 40), (K,), eps=1e-6, atol=1e-7)


def test_gradient_vanishes_at_the_optimal_gain():
    """K* is optimal from every consistent initial window, so dJ/dK = 0 there (up to the
    truncated tail gamma^horizon), but not at a perturbed gain."""
    problem = _problem()
    K_star = problem.ground_truth().K.clone().requires_grad_(True)
    (g_star,) = torch.autograd.grad(discounted_cost(problem, K_star, 80).sum(), K_star)
    K_off = (K_star.detach() + 0.02).requires_grad_(True)
    (g_off,) = torch.autograd.grad(discounted_cost(problem, K_off, 80).sum(), K_off)
    assert g_star.abs().max() < 1e-9
    assert g_off.abs().max() > 1e4 * g_star.abs().max()
