"""Value iteration finds the weak directions only for the episodes that stop in an iteration;
the reported result is the one of finding them every iteration (the reference)."""

from __future__ import annotations

import torch

import torch_msql as tm
from torch_msql.learning.value_iteration import MultistepQLearner

from conftest import random_plants, sinusoid_reference


def _learn(lazy: bool, monkeypatch, max_iterations=12):
    monkeypatch.setattr(MultistepQLearner, "lazy_weak", lambda self: lazy)
    problem = tm.TrackingProblem(random_plants(6, 6, 1, 1, 0.9, seed=4), sinusoid_reference(1), 1.0, 0.1,
                                 torch.linspace(0.3, 0.9, 6), 6)
    f = problem.nz * (problem.nz + 1) // 2
    learner = MultistepQLearner(problem, tm.LearnerSettings(samples=f + 10, max_iterations=max_iterations),
                                tm.Probing("gaussian", 0.5, 6, 1, seed=2))
    while not learner.done:
        learner.step()
    return learner


def test_weak_directions_found_at_the_end_are_those_found_every_iteration(monkeypatch):
    ref, got = _learn(False, monkeypatch), _learn(True, monkeypatch)
    assert any(ref.monitor.weak), "no weak direction: the test shows nothing"
    assert not bool(got.converged.all()) and bool(got.converged.any())   # both ways of stopping
    assert got.monitor.weak == ref.monitor.weak
    assert torch.equal(got.monitor.weak_limit, ref.monitor.weak_limit)
    assert [d["message"] for d in got.status_details()] == [d["message"] for d in ref.status_details()]
    assert torch.equal(got.K, ref.K)
