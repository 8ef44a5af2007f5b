"""Multistep Q-learning against the Riccati ground truth."""

import pytest
import torch

import torch_msql as tm
from conftest import DT, learn, max_abs, random_plants, sinusoid_reference
from torch_msql.learning.features import kernel_to_theta, quadratic_features, theta_to_kernel
from torch_msql.learning.base import step_size
from torch_msql.learning.lstsq import solve_bellman_lstsq


def test_features_round_trip():
    g = torch.Generator().manual_seed(0)
    S = torch.randn(3, 5, 5, generator=g, dtype=DT)
    H = S + S.transpose(-1, -2)
    torch.testing.assert_close(theta_to_kernel(kernel_to_theta(H), 5), H)
    z = torch.randn(3, 4, 5, generator=g, dtype=DT)
    direct = torch.einsum("bsi,bij,bsj->bs", z, H, z)
    torch.testing.assert_close((quadratic_features(z) * kernel_to_theta(H).unsqueeze(1)).sum(-1), direct)


def test_features_are_the_upper_triangle_of_the_outer_product():
    z = torch.randn(3, 4, 6, generator=torch.Generator().manual_seed(2), dtype=DT)
    i, k = torch.triu_indices(6, 6)
    outer = z.unsqueeze(-1) * z.unsqueeze(-2)
    assert torch.equal(quadratic_features(z), outer[..., i, k])
    w = z.clone().requires_grad_(True)          # the path that records a graph
    quadratic_features(w).sum().backward()
    # d/dz_j of sum_{i<=k} z_i z_k = sum_i z_i + z_j
    torch.testing.assert_close(w.grad, z.sum(-1, keepdim=True) + z, rtol=1e-14, atol=1e-14)


def test_episodes_with_non_finite_data_leave_the_others_untouched():
    g = torch.Generator().manual_seed(3)
    Phi = torch.randn(4, 12, 6, generator=g, dtype=DT)
    Y = torch.randn(4, 12, generator=g, dtype=DT)
    alone = solve_bellman_lstsq(Phi[[0, 3]], Y[[0, 3]])
    Phi[1, 2, 3], Y[2, 5] = float("nan"), float("inf")
    res = solve_bellman_lstsq(Phi, Y)
    assert res.finite.tolist() == [True, False, False, True]
    assert torch.equal(res.theta[[1, 2]], torch.zeros(2, 6, dtype=DT))
    torch.testing.assert_close(res.theta[[0, 3]], alone.theta, rtol=1e-12, atol=0.0)


def test_an_episode_solves_alike_at_any_position_in_any_batch():
    """201 rows x 190 features (blocks of 305,520 bytes, not a multiple of 64): LAPACK's QR alone
    rounds differently at odd positions; the padded system gives every episode the numbers it
    gets alone, with and without an episode short of full rank beside it."""
    g = torch.Generator().manual_seed(0)
    Phi = torch.randn(6, 201, 190, generator=g, dtype=DT)
    Y = torch.randn(6, 201, generator=g, dtype=DT)
    for deficient in (False, True):
        P = Phi.clone()
        if deficient:
            P[2, :, -1] = P[2, :, 0]
        whole = solve_bellman_lstsq(P, Y, ninputs=1)
        assert int(whole.rank[2]) == 190 - deficient
        for b in range(6):
            alone = solve_bellman_lstsq(P[b:b + 1], Y[b:b + 1], ninputs=1)
            assert torch.equal(alone.theta[0], whole.theta[b]) and torch.equal(alone.cond[0], whole.cond[b])


def test_least_squares_records_a_graph_when_asked():
    g = torch.Generator().manual_seed(4)
    Phi = torch.randn(3, 12, 6, generator=g, dtype=DT)
    Y = torch.randn(3, 12, generator=g, dtype=DT)
    Phi[1, :, -1] = Phi[1, :, 0]                        # one episode short of full rank
    plain = solve_bellman_lstsq(Phi, Y)
    P = Phi.clone().requires_grad_(True)
    graphed = solve_bellman_lstsq(P, Y)
    assert torch.equal(graphed.theta.detach(), plain.theta)
    (g_phi,) = torch.autograd.grad(graphed.theta[0].sum(), P)
    # theta_0 = (A'A)^-1 A'y of episode 0 alone: its gradient, by a central difference
    d = torch.zeros_like(Phi)
    d[0, 3, 2] = 1e-6
    fd = (solve_bellman_lstsq(Phi + d, Y).theta[0].sum() - solve_bellman_lstsq(Phi - d, Y).theta[0].sum()) / 2e-6
    assert abs(float(g_phi[0, 3, 2]) - float(fd)) <= 1e-6 * max(1.0, abs(float(fd)))
    assert torch.equal(g_phi[2], torch.zeros_like(g_phi[2]))


def test_step_size_rule():
    assert [step_size(4.0, j) for j in range(5)] == [1, 5, 6, 7, 9]
    assert [step_size(0.0, j) for j in range(5)] == [1] * 5


def test_least_squares_recovers_h_star_from_its_own_fixed_point():
    """With H^j = H*, K^j = K*, eq. 28 holds exactly for H*: the batched solve must return it."""
    plants = random_plants(5, 2, 1, 1, 0.95, seed=1)
    problem = tm.TrackingProblem(plants, sinusoid_reference(1), 1.0, 0.3, 0.7, 2)
    truth = problem.ground_truth()
    learner = tm.MultistepQLearner(problem, tm.LearnerSettings(samples=40),
                                   tm.Probing("gaussian", 0.5, 5, 1, seed=0), H0=truth.H, K0=truth.K)
    from torch_msql.learning.rollouts import collect
    data, _, _ = collect("window_start", problem, learner.state, learner.k, truth.K,
                         learner.probing, 40, 5)
    H, res = learner.solve(data)
    assert (res.rank == 28).all()
    # Exact data: only rounding separates H from H*. The least-squares forward error bound for a
    # zero-residual system is of order eps cond(Phi_s) per unit of the solution, times a
    # dimension factor (here max(rows, f) = 40); measured here 0.01-0.23 of eps cond max|H*|.
    bound = 40 * torch.finfo(DT).eps * res.cond * truth.H.abs().flatten(1).amax(-1)
    assert (max_abs(H, truth.H) <= bound).all()
    assert (bound < 1e-7).all()                      # and the bound is no vacuous claim


def test_paper_experiment_reaches_the_optimum(paper_problem):
    truth = paper_problem.ground_truth()
    learner = learn(paper_problem, samples=30, signal="paper", scale=0.001, max_iterations=50)
    assert learner.converged.all()
    assert max_abs(learner.H, truth.H).max() < 1e-8
    assert max_abs(learner.K, truth.K).max() < 1e-6
    assert learner.status() == ["ok"]


def test_batch_of_different_plants_each_recovers_its_own_h_star():
    plants = random_plants(16, 2, 1, 1, 0.9, seed=7)
    problem = tm.TrackingProblem(plants, sinusoid_reference(1), 1.0, 1.0, 0.5, 2)
    truth = problem.ground_truth()
    learner = learn(problem)
    assert learner.converged.all()
    errors = max_abs(learner.H, truth.H)
    assert errors.max() < 1e-4           # the contract
    assert errors.max() < 1e-9           # what float64 reaches here


@pytest.mark.parametrize("batch", [1, 3, 7])
def test_batched_equals_per_episode(batch):
    """The batched learner gives each episode what a learner of that episode alone gives."""
    plants = random_plants(batch, 2, 1, 1, 0.9, seed=11)
    ref = sinusoid_reference(1)
    kwargs = dict(signal="paper", scale=0.05, max_iterations=12, tol=0.0)
    together = learn(tm.TrackingProblem(plants, ref, 1.0, 1.0, 0.5, 2), **kwargs)
    for b in range(batch):
        alone_plant = tm.LinearPlant(plants.A[b:b + 1], plants.B[b:b + 1], plants.C[b:b + 1])
        alone = learn(tm.TrackingProblem(alone_plant, ref, 1.0, 1.0, 0.5, 2), **kwargs)
        torch.testing.assert_close(together.H[b:b + 1], alone.H, rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(together.K[b:b + 1], alone.K, rtol=1e-9, atol=1e-12)
        assert together.transitions[b] == alone.transitions[0]


def test_one_step_and_multistep_both_converge_multistep_faster():
    plants = random_plants(4, 2, 1, 1, 0.9, seed=5)
    problem = tm.TrackingProblem(plants, sinusoid_reference(1), 1.0, 1.0, 0.5, 2)
    truth = problem.ground_truth()
    one = learn(problem, beta=0.0, max_iterations=200, reuse="none")       # one solve per collection
    multi = learn(problem, beta=4.0, max_iterations=200)
    kept = learn(problem, beta=0.0, max_iterations=200)    # reuse auto: swept on every row kept
    for learner in (one, multi, kept):
        assert learner.converged.all()
        assert max_abs(learner.K, truth.K).max() < 1e-6
    assert (multi.iterations < one.iterations).all()
    assert (kept.iterations < multi.iterations).all()


@pytest.mark.parametrize("n,m,p,radius,gamma", [
    (4, 2, 2, 0.9, 0.5),     # MIMO, pN = n
    (2, 1, 1, 1.1, 0.5),     # open-loop unstable
    (3, 2, 1, 1.05, 0.6),    # unstable, two inputs, N = 3
])
def test_generic_plants(n, m, p, radius, gamma):
    plants = random_plants(4, n, m, p, radius, seed=2)
    N = int(tm.observability_index(plants.A, plants.C).max())
    problem = tm.TrackingProblem(plants, sinusoid_reference(p), 1.0, 1.0, gamma, N)
    truth = problem.ground_truth()
    learner = learn(problem, max_iterations=150)
    assert learner.converged.all(), learner.status()
    assert max_abs(learner.K, truth.K).max() < 1e-6
    assert max_abs(learner.H, truth.H).max() < 1e-6


def test_every_step_protocol_is_biased(paper_problem):
    """SPEC section 6: probing inside the windows biases the multistep target."""
    truth = paper_problem.ground_truth()
    biased = learn(paper_problem, samples=30, signal="paper", scale=0.001, schedule="every_step",
                   max_iterations=20)
    clean = learn(paper_problem, samples=30, signal="paper", scale=0.001, max_iterations=20)
    assert max_abs(biased.H, truth.H).max() > 1e3 * max_abs(clean.H, truth.H).max()


def test_lstsq_flags_a_non_finite_episode_and_solves_the_rest():
    g = torch.Generator().manual_seed(0)
    Phi = torch.randn(3, 12, 4, generator=g, dtype=DT)
    theta = torch.randn(3, 4, generator=g, dtype=DT)
    Y = torch.einsum("brf,bf->br", Phi, theta)
    Y[1, 5] = float("nan")
    res = solve_bellman_lstsq(Phi, Y)
    assert res.finite.tolist() == [True, False, True]
    torch.testing.assert_close(res.theta[[0, 2]], theta[[0, 2]])
