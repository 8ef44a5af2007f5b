"""Active-only work (learning/active.py): finished episodes leave the batch, and every result is
the one of the run where all episodes ride along every iteration (the reference), to 1e-12 of
each episode's max|H| (on the noise-free sweep bit for bit; where the rows have exact linear
relations, as with pN > n below, the invariants' basis has as many columns as the batch needs,
so its products round differently: measured 1.4e-13). Noisy episodes are collected by the
general step, which is not padded to 64-byte blocks: as a subset one of their rows' costs can
differ in its last bit, and they are held to their solves' resolution, eps cond."""

from __future__ import annotations

import pytest
import torch

import torch_msql as tm
from torch_msql.learning import active
from torch_msql.system.noise import Noise

from conftest import random_plants, sinusoid_reference


def _sweep(noise: bool):
    plant = tm.LinearPlant.ups_inverter(Ro=torch.linspace(40.0, 60.0, 12).tolist())
    ref = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4)
    problem = tm.TrackingProblem(plant, ref, 0.1, 0.001, torch.linspace(0.3, 0.9, 12), 2)
    if noise:   # the noise-free half converges first, the noisy half learns on as a subset
        problem.noise = Noise(torch.tensor([0.0] * 6 + [1e-6] * 6), torch.tensor([0.0] * 6 + [1e-7] * 6), 12, seed=5)
    return problem


def _learn(problem, enabled: bool, monkeypatch, signal="gaussian", scale=0.01, samples=30):
    monkeypatch.setattr(active, "ENABLED", enabled)
    probing = tm.Probing(signal, scale, problem.batch, problem.plant.ninputs, seed=1)
    learner = tm.MultistepQLearner(problem, tm.LearnerSettings(max_iterations=40, samples=samples), probing)
    subsets = []
    while not learner.done:
        subsets.append(learner.active_only(learner.active) is not None)
        learner.step()
    return learner, subsets


def _same(a, b, subsets, cond_rtol=1e-9, resolved=False):
    """``resolved``: H and K to what the episode's solves resolve, eps cond, where that is larger
    than 1e-12 (noisy episodes that learn on as a subset: one target of the subset's batched
    products differed in its last bit, 8.7e-19, and the noisy iterations carry that at the
    solve's resolution, measured 3e-11 of max|H| against eps cond 1.1e-9)."""
    assert any(subsets), "no iteration ran on a subset: the test shows nothing"
    for name in ("converged", "failed", "iterations", "transitions"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert a.iteration == b.iteration
    cond = b.monitor.cond.double()
    h_rtol = torch.full_like(cond, 1e-12)
    if resolved:
        h_rtol = torch.nan_to_num(torch.finfo(torch.float64).eps * cond, nan=1e-12).clamp_min(1e-12)
    for name in ("H", "K"):        # relative to each episode's largest entry
        x, y = getattr(a, name), getattr(b, name)
        assert bool(((x - y).abs().flatten(1).amax(-1) <= h_rtol * y.abs().flatten(1).amax(-1)).all()), name
    assert a.status() == b.status()
    for da, db in zip(a.status_details(), b.status_details()):
        assert da["status"] == db["status"] and da["rank"] == db["rank"] and da["iteration"] == db["iteration"]
    for name, rtol in (("rank", 0.0), ("cond", cond_rtol), ("growth", 1e-9), ("fault", 0.0)):
        assert torch.allclose(getattr(a.monitor, name).double(), getattr(b.monitor, name).double(),
                              rtol=rtol, atol=0.0, equal_nan=True), name
    gap = (a.monitor.dH - b.monitor.dH).abs()            # dH: a difference of H's
    assert bool(((gap <= h_rtol * b.monitor.Hmax) | (a.monitor.dH.isnan() & b.monitor.dH.isnan())).all())


@pytest.mark.slow
@pytest.mark.parametrize("noise", [False, True], ids=["clean", "noisy"])
def test_active_only_equals_all_episodes_on_the_sweep(noise, monkeypatch):
    ref, _ = _learn(_sweep(noise), False, monkeypatch)
    got, subsets = _learn(_sweep(noise), True, monkeypatch)
    _same(got, ref, subsets, resolved=noise)
    assert len(set(got.iterations.tolist())) > 1      # they did finish at different iterations


@pytest.mark.slow
def test_active_only_equals_all_episodes_on_random_mimo_plants(monkeypatch):
    def problem():
        return tm.TrackingProblem(random_plants(6, 3, 2, 2, 0.9, seed=11), sinusoid_reference(2), 1.0, 0.1,
                                  torch.linspace(0.3, 0.9, 6), 3)
    ref, _ = _learn(problem(), False, monkeypatch, scale=0.5, samples=136)   # l = 16: 136 unknowns
    got, subsets = _learn(problem(), True, monkeypatch, scale=0.5, samples=136)
    # cond is of the features with the invariants appended as unit rows after column scaling,
    # which depends on the basis chosen for the invariants' span (how many columns the batch
    # needs), not only on the span: measured up to 1e-3 on one machine and 3.2e-3 on another
    # (numpy 2.4.6). cond only enters as a decade threshold (cond_limit) and through the stopping
    # tolerance, whose outcomes (converged, iterations, status) _same compares exactly, so the
    # number itself is held to a 5% band: what a reader of cond would call the same value.
    _same(got, ref, subsets, cond_rtol=5e-2)


def test_step_hooks_keep_every_episode_in_the_batch(monkeypatch):
    problem = _sweep(False)
    learner = tm.MultistepQLearner(problem, tm.LearnerSettings(), tm.Probing("paper", 1e-3, 12, 1, seed=0))
    learner.converged[0] = True
    assert learner.active_only(learner.active) is not None
    with problem.step_hook(lambda s, u, n, step: step(s, u, n)):
        assert learner.active_only(learner.active) is None
