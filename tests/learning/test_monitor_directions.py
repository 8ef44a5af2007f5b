"""EpisodeMonitor keeps the directions as vectors and writes them out when read: the texts are
those of the per-episode loop that described them every iteration (the reference, below)."""

from __future__ import annotations

import math

import pytest
import torch

import torch_msql as tm
from torch_msql.learning.identifiability import describe_direction
from torch_msql.formatting import fmt_number
from torch_msql.learning.monitor import MAX_DIRECTIONS, EpisodeMonitor

from conftest import random_plants, sinusoid_reference


def _reference(monitor, active, res, invariants, old):
    """The per-episode loop of db5e441's EpisodeMonitor.record, on the same arguments."""
    l = len(monitor.labels)
    i, k = torch.triu_indices(l, l)
    on_gain = torch.tensor([lab.endswith("(k)") for lab in monitor.labels])[k]
    null = res.null
    lost = null.count.cpu() if null is not None else torch.zeros(active.shape[0], dtype=torch.long)
    nb = null.basis.cpu().double() if null is not None else None
    inv_basis = invariants.basis.cpu().double()
    weak = None if res.weak is None else res.weak.cpu().double()
    weak_size = None if res.weak_size is None else res.weak_size.cpu().double()
    described = (lost > 0) | (invariants.count.cpu() > 0)
    if weak_size is not None:
        described |= torch.isfinite(weak_size).any(-1)
    dirs, weaks = old
    for b in torch.nonzero(active.cpu() & ~described).flatten().tolist():
        dirs[b], weaks[b] = [], []
    for b in torch.nonzero(active.cpu() & described).flatten().tolist():
        cols = []
        if null is not None and int(lost[b]):
            cols = [nb[b, :, c] for c in range(nb.shape[-1]) if nb[b, :, c].abs().sum() > 0]
            cols.sort(key=lambda v: -float(v[on_gain].norm()))
        cols += [inv_basis[b, :, c] for c in range(inv_basis.shape[-1]) if inv_basis[b, :, c].abs().sum() > 0]
        dirs[b] = [describe_direction(v, monitor.labels) for v in cols[:MAX_DIRECTIONS]]
        weaks[b] = [] if weak is None else [
            f"{describe_direction(weak[b, :, c], monitor.labels)} "
            f"(excitation {fmt_number(float(weak_size[b, c]))} s_max)"
            for c in range(weak.shape[-1]) if math.isfinite(float(weak_size[b, c]))]


@pytest.mark.parametrize("case", ["invariants", "weak_and_lost"])
def test_directions_read_out_equal_the_per_episode_texts(case, monkeypatch):
    if case == "invariants":      # pN > n: exact linear relations of the window; two references
        problem = tm.TrackingProblem(random_plants(5, 3, 1, 2, 0.9, seed=8), sinusoid_reference(2), 1.0, 0.1,
                                     torch.linspace(0.3, 0.9, 5), 3)
        settings = dict(max_iterations=8)
    else:                         # order 6: weak directions; a coarse cut-off: lost rank
        problem = tm.TrackingProblem(random_plants(5, 6, 1, 1, 0.9, seed=4), sinusoid_reference(1), 1.0, 0.1,
                                     torch.linspace(0.3, 0.9, 5), 6)
        settings = dict(max_iterations=6, rank_rtol=3e-10)
        monkeypatch.setattr(tm.MultistepQLearner, "lazy_weak", lambda self: False)
    f = problem.nz * (problem.nz + 1) // 2
    learner = tm.MultistepQLearner(problem, tm.LearnerSettings(samples=f + 10, **settings),
                                   tm.Probing("gaussian", 0.5, 5, 1, seed=3))
    old = ([[] for _ in range(5)], [[] for _ in range(5)])
    real = EpisodeMonitor.record
    seen = {"dirs": 0, "weak": 0}

    def record(self, iteration, active, res, invariants, *args, **kwargs):
        real(self, iteration, active, res, invariants, *args, **kwargs)
        _reference(self, active, res, invariants, old)
        assert self.directions == old[0] and self.weak == old[1]
        seen["dirs"] += sum(map(len, old[0]))
        seen["weak"] += sum(map(len, old[1]))

    monkeypatch.setattr(EpisodeMonitor, "record", record)
    while not learner.done:
        learner.step()
    assert seen["dirs"] > 0, "no direction described: the test shows nothing"
    if case == "weak_and_lost":
        assert seen["weak"] > 0 and bool((learner.monitor.undetermined > 0).any())
    sd = learner.monitor.state_dict()
    fresh = EpisodeMonitor(5, f, learner.monitor.scale, 1e6, learner.monitor.labels)
    fresh.load_state_dict(sd)
    assert fresh.directions == old[0] and fresh.weak == old[1]
