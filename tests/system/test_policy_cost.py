"""The exact discounted cost of a gain (system/policy_cost.py) against independent references:
long rollouts of the same windows, scipy's discrete Lyapunov solver, the Riccati solution."""

import math

import numpy as np
import pytest
import scipy.linalg
import torch

import torch_msql as tm
from torch_msql.system.draws import STREAMS, keyed_normal
from torch_msql.system.evaluation import discounted_cost, excited_windows
from torch_msql.system.policy_cost import (cost_report, flat_state, improvement_gap, initial_map, initial_moment,
                                           loop_maps, policy_cost, stein)
from torch_msql.system.riccati import augmented_system

from conftest import random_plants, sinusoid_reference

GAMMAS = [0.009, 0.5, 0.9]


@pytest.fixture
def paper3() -> tm.TrackingProblem:
    """The paper's plant at three discounts, one episode each."""
    plant = tm.LinearPlant.ups_inverter()
    ref = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4)
    return tm.TrackingProblem(plant, ref, 0.1, 0.001, GAMMAS, 2, batch=3)


def _gains(truth, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"K*": truth.K, "1.1 K*": 1.1 * truth.K, "K = 0": torch.zeros_like(truth.K),
            "random": truth.K + 0.05 * torch.randn(truth.K.shape, generator=g, dtype=truth.K.dtype)}


def test_exact_cost_matches_a_long_rollout(paper3):
    """S0' P_K S0 over the same excited windows equals the discounted rollout (horizon with
    gamma^T <= 1e-15: truncation below rounding)."""
    truth = paper3.ground_truth()
    windows = excited_windows(paper3, 8, seed=3)
    S0 = flat_state(windows)                                          # (batch, 8, D)
    for label, K in _gains(truth).items():
        maps = loop_maps(paper3, K)
        W = maps.Ce @ paper3.Q @ maps.Ce.mT + maps.Cu @ paper3.R @ maps.Cu.mT
        P, finite = stein(maps.A, W, paper3.gamma)
        assert bool(finite.all()), label
        exact = torch.einsum("bsi,bij,bsj->b", S0, P, S0)
        reference = discounted_cost(paper3, K, 330, windows)         # 0.9^330 < 1e-15
        assert torch.allclose(exact, reference, rtol=1e-11, atol=0), (label, exact, reference)


def test_stein_matches_scipy_lyapunov(paper3):
    """The doubling against scipy's direct discrete Lyapunov solver."""
    truth = paper3.ground_truth()
    maps = loop_maps(paper3, 1.1 * truth.K)
    W = maps.Cu @ paper3.R @ maps.Cu.mT + maps.Ce @ paper3.Q @ maps.Ce.mT
    P, _ = stein(maps.A, W, paper3.gamma)
    for b, g in enumerate(GAMMAS):
        a = math.sqrt(g) * maps.A[b].numpy()
        ref = scipy.linalg.solve_discrete_lyapunov(a.T, W[b].numpy())
        assert np.abs(P[b].numpy() - ref).max() <= 1e-10 * np.abs(ref).max()


def test_initial_map_reproduces_the_excited_windows(paper3):
    """S0 = L v for the very draws excited_windows makes (its keyed streams, its order)."""
    count, seed = 5, 11
    windows = excited_windows(paper3, count, seed=seed, state_scale=0.5, input_scale=2.0)
    n, q, m, N = 2, 2, 1, 2
    episodes = torch.arange(3)
    draw = lambda part, shape: keyed_normal(seed, STREAMS["windows"], episodes, part, shape)  # noqa: E731
    v = torch.cat([draw(0, (count, n)), draw(1, (count, q)), draw(2, (count, N, m)).flatten(-2)], -1)
    L = initial_map(paper3, state_scale=0.5, input_scale=2.0)
    assert torch.allclose(torch.einsum("bdv,bsv->bsd", L, v), flat_state(windows), rtol=1e-13, atol=1e-15)
    Sigma0 = initial_moment(paper3, 0.5, 2.0)
    assert torch.allclose(Sigma0, L @ L.mT)


def test_optimal_cost_is_the_riccati_value(paper3):
    """J(K*) = E[X' P* X], P* from the discounted ARE (scipy), X = [x; w] of the windows."""
    truth = paper3.ground_truth()
    Sigma0 = initial_moment(paper3)
    riccati = (truth.P * Sigma0[:, :4, :4]).sum((-2, -1))
    assert torch.allclose(policy_cost(paper3, truth.K, Sigma0), riccati, rtol=1e-10)
    report = cost_report(paper3, truth.K, truth.K, truth.H[:, -1:, -1:], Sigma0)
    assert torch.allclose(report.cost_star, riccati, rtol=1e-10)


def test_excess_cost_zero_at_the_optimum_and_positive_off_it(paper3):
    """0 at K* (the direct ratio of the two Stein costs to the Riccati value agrees within 1e-9);
    off K* positive, equal to the direct ratio where that has digits to spare, and quadratic."""
    truth = paper3.ground_truth()
    Huu = truth.H[:, -1:, -1:]
    riccati = (truth.P * initial_moment(paper3)[:, :4, :4]).sum((-2, -1))
    at_star = cost_report(paper3, truth.K, truth.K, Huu)
    assert bool((at_star.excess.abs() <= 1e-12).all())
    assert bool(((policy_cost(paper3, truth.K) / riccati - 1).abs() <= 1e-9).all())
    g = torch.Generator().manual_seed(1)
    direction = torch.randn(truth.K.shape, generator=g, dtype=torch.float64)
    for eps in (1e-1, 1e-2):
        K = truth.K + eps * direction
        excess = cost_report(paper3, K, truth.K, Huu).excess
        assert bool((excess > 0).all()), excess
        direct = policy_cost(paper3, K) / riccati - 1
        assert torch.allclose(excess, direct, rtol=1e-6), (excess, direct)
    small = cost_report(paper3, truth.K + 1e-4 * direction, truth.K, Huu).excess
    smaller = cost_report(paper3, truth.K + 1e-5 * direction, truth.K, Huu).excess
    assert torch.allclose(small / smaller, torch.full_like(small, 100.0), rtol=1e-3)   # quadratic in dK


def test_unstable_gain_costs_inf_and_unstable_but_finite_is_told_apart():
    """An open-loop unstable plant (radius 1.2) under K = 0: at gamma 0.9 sqrt(gamma) 1.2 > 1, J
    infinite; at gamma 0.5 J is finite (0.85 < 1) but the loop is unstable (the rollout agrees)."""
    plant = random_plants(1, 3, 1, 1, 1.2, seed=4)
    problem = tm.TrackingProblem(plant, sinusoid_reference(1), 1.0, 0.1, [0.9, 0.5], 3, batch=2)
    truth = problem.ground_truth()
    report = cost_report(problem, torch.zeros_like(truth.K), truth.K, truth.H[:, -1:, -1:])
    assert report.excess[0] == math.inf and report.cost[0] == math.inf and not bool(report.finite[0])
    assert math.isfinite(float(report.excess[1])) and float(report.excess[1]) > 0
    assert not bool(report.stable.any()) and bool((report.radius > 1.0).all())
    assert bool(report.finite[1])
    windows = excited_windows(problem, 4, seed=0)
    S0 = flat_state(windows)
    maps = loop_maps(problem, torch.zeros_like(truth.K))
    W = maps.Ce @ problem.Q @ maps.Ce.mT + maps.Cu @ problem.R @ maps.Cu.mT
    P, _ = stein(maps.A, W, problem.gamma)
    exact = torch.einsum("sd,de,se->", S0[1], P[1], S0[1])
    assert torch.allclose(exact, discounted_cost(problem, torch.zeros_like(truth.K), 400, windows)[1], rtol=1e-9)
    nan_gain = torch.full_like(truth.K, math.nan)
    bad = cost_report(problem, nan_gain, truth.K, truth.H[:, -1:, -1:])
    assert bool((bad.excess == math.inf).all()) and not bool(bad.stable.any())


def _evaluated_kernel(problem, truth, K_X):
    """The model's Q-kernel of ``u = -K_X X`` in z coordinates (as ground_truth builds H*)."""
    p = problem.plant
    Tm, B1, _, Pi = augmented_system(p.A, p.B, p.C, problem.exo.F, problem.exo.Cr, problem.Q)
    g = problem.gamma.reshape(-1, 1, 1)
    P = torch.stack([torch.as_tensor(scipy.linalg.solve_discrete_lyapunov(
        (math.sqrt(float(g[b])) * (Tm[b] - B1[b] @ K_X[b])).numpy().T,
        (Pi[b] + K_X[b].T @ problem.R[b] @ K_X[b]).numpy())) for b in range(problem.batch)])
    Ht = torch.cat([torch.cat([Pi + g * Tm.mT @ P @ Tm, g * Tm.mT @ P @ B1], -1),
                    torch.cat([g * B1.mT @ P @ Tm, problem.R + g * B1.mT @ P @ B1], -1)], -2)
    M, nX = truth.M, Tm.shape[-1]
    H = torch.cat([torch.cat([M.mT @ Ht[:, :nX, :nX] @ M, M.mT @ Ht[:, :nX, nX:]], -1),
                   torch.cat([Ht[:, nX:, :nX] @ M, Ht[:, nX:, nX:]], -1)], -2)
    return 0.5 * (H + H.mT), K_X @ M


def test_improvement_gap_is_a_tight_lower_bound(paper3):
    """From the evaluated kernel of K (no model inside the estimate): below the exact excess,
    and equal to it to first order near K*."""
    truth = paper3.ground_truth()
    Sigma0 = initial_moment(paper3)
    D = Sigma0.shape[-1]
    # zp = [ubar; ybar; w[k-N]]: the rows of S = [x; w; ubar; ybar; wbar] that hold them (n = q = N = 2)
    rows = [4, 5, 6, 7, 8 + 2, 8 + 3]
    Z = torch.eye(D, dtype=torch.float64)[rows].expand(3, -1, -1)
    zp_moment = Z @ Sigma0 @ Z.mT
    g = torch.Generator().manual_seed(2)
    direction = torch.randn(truth.K_X.shape, generator=g, dtype=torch.float64)
    for eps in (0.1, 1e-3):
        H_K, K = _evaluated_kernel(paper3, truth, truth.K_X + eps * direction)
        gap = improvement_gap(H_K, K, zp_moment, 1)
        excess = cost_report(paper3, K, truth.K, truth.H[:, -1:, -1:], Sigma0).excess
        assert bool((gap > 0).all()) and bool((gap <= excess * (1 + 1e-9)).all()), (gap, excess)
        if eps < 1e-2:
            assert torch.allclose(gap, excess, rtol=1e-2), (gap, excess)


def test_loop_spectrum_is_the_radius_and_the_reference_generators(paper3):
    """cost_report takes rho(A_K) on S as max(closed-loop radius, rho(F)) (w is driven by nothing
    else): checked against the eigenvalues of A_K itself, for stabilizing and destabilizing gains
    (radius up to about 2) and an unstable-looking F (a sinusoid: rho(F) = 1)."""
    from torch_msql.system.evaluation import closed_loop_radius
    truth = paper3.ground_truth()
    for name, K in {**_gains(truth), "-10 y": torch.zeros_like(truth.K).index_fill_(-1, torch.tensor([2]), -10.0),
                    "3 K*": 3.0 * truth.K}.items():
        direct = torch.linalg.eigvals(loop_maps(paper3, K).A).abs().amax(-1)
        split = torch.maximum(closed_loop_radius(paper3, K), torch.linalg.eigvals(paper3.exo.F).abs().amax(-1))
        assert torch.allclose(direct, split, rtol=1e-9, atol=0), (name, direct, split)


def test_policy_cost_given_the_closed_loop_radius_equals_the_one_that_finds_rho_itself(paper3):
    """policy_cost(..., radius=closed_loop_radius) (the run's J(K*)) against policy_cost finding
    rho(A_K) by eigvals of A_K: the same doubling, so equal; inf where sqrt(gamma) rho >= 1
    (K = 0 on an open-loop unstable plant at gamma 0.9), finite at gamma 0.5."""
    from torch_msql.system.evaluation import closed_loop_radius
    truth = paper3.ground_truth()
    Sigma0 = initial_moment(paper3)
    for name, K in _gains(truth).items():
        given = policy_cost(paper3, K, Sigma0, radius=closed_loop_radius(paper3, K))
        assert torch.equal(given, policy_cost(paper3, K, Sigma0)), name
    plant = random_plants(1, 3, 1, 1, 1.2, seed=4)
    problem = tm.TrackingProblem(plant, sinusoid_reference(1), 1.0, 0.1, [0.9, 0.5], 3, batch=2)
    K0 = torch.zeros_like(problem.ground_truth().K)
    given = policy_cost(problem, K0, radius=closed_loop_radius(problem, K0))
    assert given[0] == math.inf and math.isfinite(float(given[1]))
    assert torch.equal(given, policy_cost(problem, K0))
