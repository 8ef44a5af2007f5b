"""Rank and conditioning from one QR (issue 21): bounds on cond from norms of R and R^-1 decide
rank and weak directions where they suffice, singular values decide the rest, and value
iteration finds cond exactly wherever a decision or a last record reads it. The truth is
NumPy's SVD of the same systems and the solve that computes every singular value."""

from __future__ import annotations

import re

import numpy as np
import torch

import torch_msql as tm
from torch_msql.learning.lstsq import exact_cond, solve_bellman_lstsq
from torch_msql.learning.value_iteration import MultistepQLearner

from conftest import random_plants, sinusoid_reference

EPS = torch.finfo(torch.float64).eps


def _systems(batch=48, rows=38, f=28, seed=0):
    """Systems with chosen singular values: well conditioned, graded to 1e-12 (weak), graded to
    1e-9 (near the weak limit), and one exactly lost direction."""
    g = torch.Generator().manual_seed(seed)
    U, _ = torch.linalg.qr(torch.randn(batch, rows, f, generator=g, dtype=torch.float64))
    V, _ = torch.linalg.qr(torch.randn(batch, f, f, generator=g, dtype=torch.float64))
    s = torch.rand(batch, f, generator=g, dtype=torch.float64) + 0.5
    s[:8] *= torch.logspace(0, -12, f, dtype=torch.float64)
    s[8:16] *= torch.logspace(0, -9, f, dtype=torch.float64)
    s[16:20, -1] = 0.0
    s[20:28] *= torch.logspace(0, -7.5, f, dtype=torch.float64)
    A = (U * s.unsqueeze(1)) @ V.mT
    Y = torch.randn(batch, rows, generator=g, dtype=torch.float64)
    return A, Y


def test_bracket_decides_as_singular_values_and_holds_the_true_cond():
    A, Y = _systems()
    full = solve_bellman_lstsq(A, Y, ninputs=1, weak=True)
    est = solve_bellman_lstsq(A, Y, ninputs=1, weak=True, estimate_cond=True)
    assert torch.equal(est.rank, full.rank) and torch.equal(est.finite, full.finite)
    assert torch.equal(est.null.count, full.null.count) and torch.equal(est.null.basis, full.null.basis)
    assert torch.equal(torch.isnan(est.weak_size), torch.isnan(full.weak_size))
    ok = ~torch.isnan(full.weak_size)
    assert torch.equal(est.weak_size[ok], full.weak_size[ok]) and torch.equal(est.weak, full.weak)
    # the solution: the same QR as gels (Householder, Q'b, back substitution), so to eps cond
    err = (est.theta - full.theta).abs().amax(-1) / full.theta.abs().amax(-1)
    assert bool((err <= 10 * EPS * full.cond).all()), err.max()
    br = est.bracket
    guessed = ~br.exact
    assert 20 < int(guessed.sum()) < A.shape[0], "every episode on one path: the test shows nothing"
    # the truth: cond from NumPy's SVD of the equilibrated system the solver saw
    As = A / A.abs().amax(1, keepdim=True)
    s = np.linalg.svd(As.numpy(), compute_uv=False)
    true = torch.from_numpy(s[:, 0] / s[:, -1])
    slack = 1e3 * EPS * true                              # rounding of the bounds, eps cond relative
    assert bool((br.lo[guessed] <= true[guessed] * (1 + slack[guessed])).all())
    assert bool((br.hi[guessed] >= true[guessed] * (1 - slack[guessed])).all())
    # bounds from norms: never wider than f (sqrt(f) on s_max, sqrt(f) on 1/s_min)
    assert bool((br.hi[guessed] <= A.shape[-1] * br.lo[guessed] * (1 + 1e-12)).all())
    # certified only where rank and weak decisions cannot turn: cond well below 1/WEAK_RTOL
    assert bool((true[guessed] < 1e8).all())
    idx = torch.nonzero(guessed).flatten()
    rel = (exact_cond(br, idx) - true[idx]).abs() / true[idx]
    assert bool((rel <= 1e3 * EPS * true[idx]).all()), rel.max()
    # where singular values were computed, cond is the full solve's
    assert torch.equal(est.cond[br.exact], full.cond[br.exact])


def _learner(estimate: bool, monkeypatch, max_iterations=40):
    monkeypatch.setattr(MultistepQLearner, "estimates_cond", lambda self: estimate and self.plain)
    problem = tm.TrackingProblem(random_plants(8, 3, 1, 1, 0.9, seed=3), sinusoid_reference(1), 1.0, 0.1,
                                 torch.linspace(0.3, 0.9, 8), 3)
    f = problem.nz * (problem.nz + 1) // 2
    learner = MultistepQLearner(problem, tm.LearnerSettings(samples=f + 10, max_iterations=max_iterations,
                                                            beta=2.0), tm.Probing("gaussian", 0.5, 8, 1, seed=2))
    conds = []
    while not learner.done:
        conds.append(learner.step().cond.clone())
    return learner, conds


def test_value_iteration_stops_and_reports_as_with_every_singular_value(monkeypatch):
    ref, ref_conds = _learner(False, monkeypatch)
    got, got_conds = _learner(True, monkeypatch)
    assert bool(ref.converged.all())
    assert torch.equal(got.iterations, ref.iterations)
    # K and H within rounding: the QR solve is gels' own (Householder, Q'b, back substitution) in
    # another blocking, each solve within about eps cond of the other, compounded at most once an
    # iteration (measured: at most 9 eps cond)
    cond = torch.tensor([float(d["cond"]) for d in ref.status_details()], dtype=torch.float64)
    bound = 4 * ref.iterations.double() * EPS * cond
    for name in ("K", "H"):
        a, b = getattr(got, name), getattr(ref, name)
        err = (a - b).abs().flatten(1).amax(-1) / b.abs().flatten(1).amax(-1)
        assert bool((err <= bound).all()), (name, err / (EPS * cond))
    assert [d["status"] for d in got.status_details()] == [d["status"] for d in ref.status_details()]
    # the same messages, but for numbers that are rounding themselves (a last max|dK| of 1e-13)
    words = lambda learner: [re.sub(r"[-+]?\d[\d.e+-]*", "#", d["message"]) for d in learner.status_details()]  # noqa: E731
    assert words(got) == words(ref)
    # an episode's last cond is found exactly (from R: rounding, eps cond relative) ...
    last = torch.tensor([float(d["cond"]) for d in ref.status_details()], dtype=torch.float64)
    mine = torch.tensor([float(d["cond"]) for d in got.status_details()], dtype=torch.float64)
    assert bool(((mine - last).abs() <= 1e3 * EPS * last * last).all())
    # ... while the iterations before it report the bracket's estimate, within a factor f
    f = got.problem.nz * (got.problem.nz + 1) // 2
    early = torch.stack(got_conds[:2]) / torch.stack(ref_conds[:2])
    assert bool(((early >= 1 / f) & (early <= f)).all()) and not bool((early == 1).all())
