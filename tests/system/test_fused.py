"""The fused simulator (system/fused.py, learning/rollouts.py) against the general step-by-step
path: the same data to rounding, and the general path wherever it does not apply."""

from __future__ import annotations

import pytest
import torch

import torch_msql as tm
from torch_msql.learning import rollouts
from torch_msql.learning.rollouts import collect, warm_up
from torch_msql.system import fused as fused_mod
from torch_msql.system.noise import Noise

from conftest import random_plants, sinusoid_reference


def _problems():
    plant = tm.LinearPlant.ups_inverter(Ro=[40.0, 50.0, 60.0])
    yield tm.TrackingProblem(plant, tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4), 0.1, 0.001, 0.5, 2)
    yield tm.TrackingProblem(random_plants(4, 4, 2, 2, 0.95, seed=3), sinusoid_reference(2), 1.0, 0.1, 0.9, 2)


@pytest.mark.parametrize("which", [0, 1])
@pytest.mark.parametrize("segment", [None, 5])
def test_fused_window_start_equals_the_general_path(which, segment, monkeypatch):
    """The fused collection (the behaviour's pieces side by side, one padded product per step)
    against the general step, one piece after another."""
    problem = list(_problems())[which]
    K = 0.5 * problem.ground_truth().K
    out = {}
    for fused in (True, False):
        monkeypatch.setattr(rollouts, "_fusable", lambda p, f=fused: f)
        probing = tm.Probing("gaussian", 0.1, problem.batch, problem.plant.ninputs, seed=0)
        state, k = warm_up(problem, problem.initial_state(), 0, probing)
        out[fused] = collect("window_start", problem, state, k, K, probing, 17, 4, segment=segment)
    (a, sa, ka), (b, sb, kb) = out[True], out[False]
    assert ka == kb and a.steps == b.steps
    for name in ("z", "cost", "zp_end"):
        x, y = getattr(a, name), getattr(b, name)
        # sums of the same products in another order: a few eps of the largest term
        assert torch.allclose(x, y, rtol=1e-13, atol=1e-13 * float(y.abs().max())), name
    for field in ("x", "w"):
        assert torch.allclose(getattr(sa, field), getattr(sb, field), rtol=1e-13, atol=1e-13), field
    for field in ("ubar", "ybar", "wbar"):
        x, y = getattr(sa.window, field), getattr(sb.window, field)
        assert torch.allclose(x, y, rtol=1e-13, atol=1e-13 * float(y.abs().max())), field
    assert torch.equal(a.discount, b.discount)


@pytest.mark.parametrize("fused", [True, False], ids=["fused", "general"])
@pytest.mark.parametrize("plant", ["inverter", "mimo"])
def test_an_episode_gets_the_same_rows_at_any_position_in_any_batch(fused, plant, monkeypatch):
    """Per-episode data are bit for bit independent of the batch around them (active-only
    subsets and shards rely on it); the fused products are padded to 64-byte blocks for it (the
    inverter's D + m = 13 doubles per row: its episodes' blocks would sit at every alignment)."""
    monkeypatch.setattr(rollouts, "_fusable", lambda p: fused)
    if plant == "inverter":
        inverter = tm.LinearPlant.ups_inverter(Ro=torch.linspace(40.0, 60.0, 12).tolist())
        problem = tm.TrackingProblem(inverter, tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4), 0.1, 0.001, 0.5, 2)
    else:
        problem = tm.TrackingProblem(random_plants(12, 4, 2, 2, 0.95, seed=3), sinusoid_reference(2), 1.0, 0.1,
                                     0.9, 2)
    K = 0.5 * problem.ground_truth().K
    m = problem.plant.ninputs
    probing = tm.Probing("gaussian", 0.1, 12, m, seed=0)
    state, k = warm_up(problem, problem.initial_state(), 0, probing)
    whole = collect("window_start", problem, state, k, K, probing, 23, 4, segment=5)[0]
    for idx in (torch.arange(5, 12), torch.tensor([1, 4, 9])):       # odd positions and strides
        sub = fused_mod.subproblem(problem, idx)
        part = collect("window_start", sub, _select(state, idx), k, K[idx], probing.select(idx), 23, 4,
                       segment=5)[0]
        for name in ("z", "cost", "zp_end"):
            assert torch.equal(getattr(whole, name)[idx], getattr(part, name)), name


def _select(state, idx):
    return type(state)(*[_select(t, idx) if isinstance(t, tuple) else t[idx] for t in state])


def test_noise_and_hooks_keep_the_general_path():
    problem = list(_problems())[0]
    assert rollouts._fusable(problem)
    problem.noise = Noise(1e-6, 0.0, problem.batch, seed=1)
    assert not rollouts._fusable(problem)
    problem.noise = None
    with problem.step_hook(lambda s, u, n, step: step(s, u, n)):
        assert not rollouts._fusable(problem)
