"""float32 x float64 grid for the pieces that take a dtype: the batched Bellman least squares, the
plant step and the learner. Tolerances are stated per case from the dtype's eps and the
conditioning, not from one machine's digits."""

import copy

import pytest
import torch

import torch_msql as tm
from conftest import random_plants, sinusoid_reference
from torch_msql.learning.features import kernel_to_theta, quadratic_features
from torch_msql.learning.lstsq import solve_bellman_lstsq

DTYPES = [torch.float32, torch.float64]


@pytest.mark.parametrize("dtype", DTYPES)
def test_batched_lstsq_recovers_an_exact_quadratic_form(dtype):
    """Y = z' H z exactly (zero residual): the forward error of the least squares is bounded by
    about eps cond(Phi_scaled) relative; 50 eps cond leaves room for the accumulation over the
    28 features and the column scaling."""
    g = torch.Generator().manual_seed(11)
    batch, rows, l = 6, 60, 7
    z = torch.randn(batch, rows, l, generator=g, dtype=torch.float64)
    M = torch.randn(batch, l, l, generator=g, dtype=torch.float64)
    H = M @ M.transpose(1, 2)
    Y = torch.einsum("brl,blk,brk->br", z, H, z)
    res = solve_bellman_lstsq(quadratic_features(z).to(dtype), Y.to(dtype))
    theta = kernel_to_theta(H)
    rel = (res.theta.double() - theta).abs().amax(-1) / theta.abs().amax(-1)
    bound = 50 * torch.finfo(dtype).eps * res.cond.double()
    assert (res.rank == theta.shape[-1]).all()
    assert (rel <= bound).all(), (rel, bound)
    if dtype == torch.float64:
        assert float(rel.max()) < 1e-10


@pytest.mark.parametrize("dtype", DTYPES)
def test_plant_step_in_each_dtype(dtype):
    """One step x' = A x + B u in the working dtype against float64: the error of a matrix-vector
    product is at most n eps (|A||x| + |B||u|) elementwise (standard rounding bound)."""
    plant64 = random_plants(5, 4, 2, 2, 0.9, seed=3)
    g = torch.Generator().manual_seed(4)
    x = torch.randn(5, 4, generator=g, dtype=torch.float64)
    u = torch.randn(5, 2, generator=g, dtype=torch.float64)
    plant = copy.deepcopy(plant64).to(dtype)
    got = plant(x.to(dtype), u.to(dtype)).double()
    want = plant64(x, u)
    scale = (plant64.A.abs() @ x.abs().unsqueeze(-1) + plant64.B.abs() @ u.abs().unsqueeze(-1))[..., 0]
    # the inputs themselves were rounded to dtype too: one more eps per term
    assert ((got - want).abs() <= 2 * (4 + 2) * torch.finfo(dtype).eps * scale + 1e-300).all()
    assert got.dtype == torch.float64 and plant.A.dtype == dtype


@pytest.mark.parametrize("dtype", DTYPES)
def test_learner_in_each_dtype_says_what_it_can(dtype):
    """Four random second-order plants at gamma 0.5, from K^0 = 0, gaussian probing 0.5. float64:
    every episode ok and K within 1e-10 relative of the Riccati K*. float32: an episode is either
    ok with K within 1e-4 relative (the bar the random-plant suite holds every ok episode to), or
    precision_limited with a message that names float64."""
    problem = tm.TrackingProblem(random_plants(4, 2, 1, 1, 0.8, seed=5), sinusoid_reference(1),
                                 1.0, 0.1, 0.5, 2)
    truth = problem.ground_truth()
    if dtype != torch.float64:
        problem = copy.deepcopy(problem).to(dtype)
    l = problem.nz
    settings = tm.LearnerSettings(samples=l * (l + 1) // 2 + 10, max_iterations=60)
    learner = tm.MultistepQLearner(problem, settings, tm.Probing("gaussian", 0.5, problem.batch, 1, seed=0,
                                                                 dtype=dtype))
    while not learner.done:
        learner.step()
    rel = (learner.K.double() - truth.K).abs().flatten(1).amax(-1) / truth.K.abs().flatten(1).amax(-1)
    details = learner.status_details()
    if dtype == torch.float64:
        assert learner.status() == [tm.Status.OK] * 4
        assert float(rel.max()) < 1e-10
        return
    for r, d in zip(rel.tolist(), details):
        if d["status"] == tm.Status.OK:
            assert r <= 1e-4
        else:
            assert d["status"] == tm.Status.PRECISION_LIMITED and "float64" in d["message"]
    assert learner.tolerance() >= 1000 * torch.finfo(dtype).eps      # a tolerance float32 can reach
