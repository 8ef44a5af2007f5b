"""Closed-form evaluation (system/evaluation.py, system/fused.py) against the step-by-step
rollout as the reference implementation."""

from __future__ import annotations

import pytest
import torch

import torch_msql as tm
from torch_msql.system.evaluation import closed_form_rms, evaluation_rms, gramian, rollout, tracking_rms
from torch_msql.system.fused import closed_loop, flatten_state, step_map, subproblem, unflatten_state
from torch_msql.system.evaluation import warm_start

from conftest import random_plants, sinusoid_reference

EPS = torch.finfo(torch.float64).eps


def _bound(steps: int) -> float:
    """Both sides sum ``steps`` squares of a stable loop; each sample carries rounding of about
    eps per product along its path (up to ``steps`` of them), times the loop's transient gain
    (at most about 10 for these gains): 1e3 steps eps (4.4e-10 at 2,000 steps), relative to the
    size of the signals (the reference amplitude, 1 here): e = y - r is a difference of signals
    of that size, so its rounding scales with them, not with e (a well-tracking gain's e is 1e-3
    of them). Measured: at most 7e-11 relative to the RMS, 4e-14 absolute."""
    return 1e3 * steps * EPS


def _sweep(batch=8, gamma=0.5):
    plant = tm.LinearPlant.ups_inverter(Ro=torch.linspace(40.0, 60.0, batch).tolist())
    ref = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4)
    return tm.TrackingProblem(plant, ref, 0.1, 0.001, gamma, 2)


@pytest.mark.parametrize("count", [0, 1, 2, 3, 7, 8, 13])
def test_gramian_is_the_sum_of_its_terms(count):
    g = torch.Generator().manual_seed(count)
    G = 0.3 * torch.randn(3, 5, 5, generator=g, dtype=torch.float64)
    W = torch.randn(3, 5, 5, generator=g, dtype=torch.float64)
    W = W @ W.transpose(-1, -2)
    expected = sum((torch.linalg.matrix_power(G, j).transpose(-1, -2) @ W @ torch.linalg.matrix_power(G, j)
                    for j in range(count)), torch.zeros_like(W))
    assert torch.allclose(gramian(G, W, count), expected, rtol=1e-13, atol=1e-13)


def test_step_map_reproduces_the_step(paper_problem):
    """s[k+1] = G s + Gu u and e = Ce s against TrackingProblem.step on a random state."""
    problem = _sweep(batch=4)
    g = torch.Generator().manual_seed(0)
    D = step_map(problem).G.shape[-1]
    s = torch.randn(4, D, generator=g, dtype=torch.float64)
    u = torch.randn(4, 1, generator=g, dtype=torch.float64)
    parts = step_map(problem)
    nxt, _, e = problem.step(unflatten_state(problem, s), u)
    assert torch.allclose(flatten_state(nxt), (parts.G @ s.unsqueeze(-1) + parts.Gu @ u.unsqueeze(-1))[..., 0],
                          rtol=1e-14, atol=1e-14)
    assert torch.allclose(e, (parts.Ce @ s.unsqueeze(-1))[..., 0], rtol=1e-14, atol=1e-14)
    assert torch.equal(problem.zp(unflatten_state(problem, s)), (parts.Z @ s.unsqueeze(-1))[..., 0])


@pytest.mark.parametrize("factor", [1.0, 1.05, 0.0])
def test_closed_form_rms_equals_the_rollout_on_the_paper_plant(factor):
    problem = _sweep()
    K = factor * problem.ground_truth().K
    ref = tracking_rms(rollout(problem, K, 2000).e, 0.5)
    got = evaluation_rms(problem, K, 2000, 0.5)
    assert torch.allclose(got, ref, rtol=_bound(2000), atol=_bound(2000))


@pytest.mark.parametrize("n,m,p", [(3, 1, 1), (6, 3, 2), (8, 2, 2)])
def test_closed_form_rms_equals_the_rollout_on_random_mimo_plants(n, m, p):
    problem = tm.TrackingProblem(random_plants(6, n, m, p, 0.95, seed=n), sinusoid_reference(p), 1.0, 0.1, 0.9, n)
    K = problem.ground_truth().K
    for steps, tail in ((2000, 0.5), (301, 0.25), (5, 1.0)):
        ref = tracking_rms(rollout(problem, K, steps).e, tail)
        assert torch.allclose(closed_form_rms(problem, K, steps, tail), ref, rtol=_bound(steps), atol=_bound(steps))


def test_a_blown_up_loop_falls_back_to_the_rollout():
    """Gains that blow the loop up past float64's range: the closed form overflows, the episode is
    rolled out step by step instead, so the values are the rollout's (Inf or NaN where it has them)."""
    problem = tm.TrackingProblem(random_plants(4, 3, 1, 1, 0.95, seed=3), sinusoid_reference(1), 1.0, 0.1, 0.9, 3)
    K = torch.full((4, 1, 8), 0.5, dtype=torch.float64)
    radius = torch.linalg.eigvals(closed_loop(problem, K)[0]).abs().amax(-1)
    assert bool((radius > 2).any())
    ref = tracking_rms(rollout(problem, K, 2000).e, 0.5)
    got = evaluation_rms(problem, K, 2000, 0.5)
    assert torch.equal(torch.isfinite(got), torch.isfinite(ref))
    fin = torch.isfinite(ref)
    assert torch.allclose(got[fin], ref[fin], rtol=1e-9, atol=0.0)


def test_step_hooks_keep_the_step_by_step_rollout():
    problem = _sweep(batch=2)
    calls = []

    def hook(state, u, noisy, step):
        calls.append(1)
        return step(state, u, noisy)

    K = problem.ground_truth().K
    with problem.step_hook(hook):
        got = evaluation_rms(problem, K, 50, 0.5)
    assert len(calls) == 50 + problem.window
    assert torch.allclose(got, tracking_rms(rollout(problem, K, 50).e, 0.5), rtol=0.0, atol=0.0)


def test_subproblem_is_the_episodes_alone():
    problem = _sweep(batch=5)
    idx = torch.tensor([1, 4])
    sub = subproblem(problem, idx)
    K = problem.ground_truth().K
    full = rollout(problem, K, 20).e[idx]
    assert torch.equal(rollout(sub, K[idx], 20, warm_start(sub)).e, full)
