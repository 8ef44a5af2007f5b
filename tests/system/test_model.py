"""The torch modules and the model-based ground truth against independent numbers."""

import numpy as np
import pytest
import scipy.linalg
import torch

import torch_msql as tm
from conftest import DT, random_plants, sinusoid_reference

# SPEC section 1 (checked there against expm of the paper's continuous model).
A_SPEC = [[0.696894, 8.654541], [-0.024116, 0.860339]]
B_SPEC = [[0.128983], [0.026696]]
F_SPEC = [[0.999507, 0.031411], [-0.031411, 0.999507]]
# The paper's printed K* (section 4) and SPEC's H* (5 significant digits).
K_PAPER = [0.037681, 0.021861, 0.187944, -0.147161, -0.116299, -0.011075]
H_SPEC = np.array([
    [1.7576e-03, 1.6033e-03, 2.0557e-02, -1.0793e-02, -1.3164e-02, -8.3747e-04, 3.8277e-05],
    [1.6033e-03, 1.4734e-03, 1.8972e-02, -9.9188e-03, -1.2152e-02, -7.6996e-04, 2.2206e-05],
    [2.0557e-02, 1.8972e-02, 2.4486e-01, -1.2771e-01, -1.5687e-01, -9.9161e-03, 1.9091e-04],
    [-1.0793e-02, -9.9188e-03, -1.2771e-01, 6.6771e-02, 8.1807e-02, 5.1831e-03, -1.4949e-04],
    [-1.3164e-02, -1.2152e-02, -1.5687e-01, 8.1807e-02, 1.0051e-01, 6.3520e-03, -1.1814e-04],
    [-8.3747e-04, -7.6996e-04, -9.9161e-03, 5.1831e-03, 6.3520e-03, 4.0236e-04, -1.1250e-05],
    [3.8277e-05, 2.2206e-05, 1.9091e-04, -1.4949e-04, -1.1814e-04, -1.1250e-05, 1.0158e-03],
])


def test_zero_order_hold_matches_spec_and_scipy():
    plant = tm.LinearPlant.ups_inverter()
    np.testing.assert_allclose(plant.A[0].numpy(), A_SPEC, atol=5e-7)
    np.testing.assert_allclose(plant.B[0].numpy(), B_SPEC, atol=5e-7)
    # Independent: scipy's expm of the continuous matrices.
    Lf, Cf, r, Ro, T = 3.56e-3, 9.92e-6, 0.4, 50.0, 1e-4
    Ac = np.array([[-1 / (Ro * Cf), 1 / Cf], [-1 / Lf, -r / Lf]])
    Bc = np.array([[0.0], [1 / Lf]])
    E = scipy.linalg.expm(np.block([[Ac, Bc], [np.zeros((1, 3))]]) * T)
    np.testing.assert_allclose(plant.A[0].numpy(), E[:2, :2], rtol=1e-12)
    np.testing.assert_allclose(plant.B[0].numpy(), E[:2, 2:], rtol=1e-12)


def test_sinusoid_exosystem():
    exo = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4)
    np.testing.assert_allclose(exo.F[0].numpy(), F_SPEC, atol=5e-7)
    w, rs = exo.w0, []
    for _ in range(200):
        rs.append(exo.reference(w))
        w = exo(w)
    t = np.arange(200) * 1e-4
    np.testing.assert_allclose(torch.cat(rs, -1)[0].numpy(), np.sin(2 * np.pi * 50 * t), atol=1e-12)


def test_parameter_lists_give_one_episode_each():
    plant = tm.LinearPlant.ups_inverter(Ro=[40.0, 50.0, 60.0])
    assert plant.A.shape == (3, 2, 2)
    single = tm.LinearPlant.ups_inverter(Ro=60.0)
    torch.testing.assert_close(plant.A[2], single.A[0], rtol=0, atol=0)


def test_ground_truth_reproduces_paper(paper_problem):
    truth = paper_problem.ground_truth()
    np.testing.assert_allclose(truth.K[0, 0].numpy(), K_PAPER, atol=5e-7)
    # Every printed entry to its printed precision (half a unit in the 5th significant digit).
    np.testing.assert_array_less(np.abs(truth.H[0].numpy() - H_SPEC), 0.5e-4 * np.abs(H_SPEC) + 1e-12)


def test_riccati_residual_and_stability():
    plants = random_plants(6, 3, 1, 1, 1.2, seed=3)
    problem = tm.TrackingProblem(plants, sinusoid_reference(1), 1.0, 0.5, 0.8, 3)
    truth = problem.ground_truth()
    for b in range(6):
        g = 0.8
        Tm = scipy.linalg.block_diag(plants.A[b].numpy(), problem.exo.F[b].numpy())
        B1 = np.vstack([plants.B[b].numpy(), np.zeros((2, 1))])
        C1 = np.hstack([plants.C[b].numpy(), -problem.exo.Cr[b].numpy()])
        Pi, R, P = C1.T @ C1, np.array([[0.5]]), truth.P[b].numpy()
        G = R + g * B1.T @ P @ B1
        res = Pi + g * Tm.T @ P @ Tm - g**2 * Tm.T @ P @ B1 @ np.linalg.solve(G, B1.T @ P @ Tm) - P
        assert np.abs(res).max() < 1e-9 * np.abs(P).max()
        closed = np.sqrt(g) * (Tm - B1 @ truth.K_X[b].numpy())
        assert np.abs(np.linalg.eigvals(closed)).max() < 1.0


@pytest.mark.parametrize("n,m,p,N", [(2, 1, 1, 2), (3, 1, 1, 4), (4, 2, 2, 2), (3, 2, 1, 3)])
def test_reconstruction_identity(n, m, p, N):
    """X[k] = [Mu, My, Mr] zp[k] along simulated trajectories with random inputs."""
    plants = random_plants(4, n, m, p, 1.05, seed=n * 10 + m)
    problem = tm.TrackingProblem(plants, sinusoid_reference(p), 1.0, 1.0, 0.5, N)
    M = torch.cat(tm.reconstruction_matrices(plants.A, plants.B, plants.C, problem.exo.F, N), -1)
    g = torch.Generator().manual_seed(0)
    state = problem.initial_state()
    errors = []
    for k in range(40):
        if k >= N:
            X = torch.cat([state.x, state.w], -1)
            errors.append((torch.einsum("bij,bj->bi", M, problem.zp(state)) - X).abs().max()
                          / X.abs().max())
        state, _, _ = problem.step(state, torch.randn(4, m, generator=g, dtype=DT))
    assert max(errors) < 1e-10


def test_observability_index():
    A = torch.diag(torch.tensor([0.5, 0.7, 0.9], dtype=DT)).unsqueeze(0)
    C = torch.tensor([[[1.0, 1.0, 1.0]]], dtype=DT)
    assert tm.observability_index(A, C).tolist() == [3]
    C_blind = torch.tensor([[[1.0, 1.0, 0.0]]], dtype=DT)        # third mode invisible
    assert tm.observability_index(A, C_blind).tolist() == [0]


def test_plant_is_differentiable():
    plant = tm.LinearPlant.ups_inverter()
    x = torch.randn(1, 2, dtype=DT, requires_grad=True)
    u = torch.randn(1, 1, dtype=DT, requires_grad=True)
    torch.autograd.gradcheck(lambda x, u: plant(x, u), (x, u))
