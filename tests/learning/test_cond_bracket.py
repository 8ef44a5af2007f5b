"""Rank and conditioning from one QR (issue 21): bounds on cond from norms of R and R^-1 decide
rank and weak directions where they suffice, singular values decide the rest, and value
iteration finds cond exactly wherever a decision or a last record reads it. The truth is
NumPy's SVD of the same systems and the solve that computes every singular value."""

from __future__ import annotations

import numpy as np
import pytest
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


def _learner(estimate: bool, monkeypatch, *, scale: float, tol: float, max_iterations: int, seed: int):
    monkeypatch.setattr(MultistepQLearner, "estimates_cond", lambda self: estimate and self.plain)
    batch = 12
    problem = tm.TrackingProblem(random_plants(batch, 3, 1, 1, 0.9, seed=seed), sinusoid_reference(1), 1.0, 0.1,
                                 torch.linspace(0.3, 0.95, batch), 3)
    f = problem.nz * (problem.nz + 1) // 2
    settings = tm.LearnerSettings(samples=f + 10, max_iterations=max_iterations, beta=2.0, tol=tol)
    learner = MultistepQLearner(problem, settings, tm.Probing("gaussian", scale, batch, 1, seed=seed + 1))
    conds = []
    while not learner.done:
        conds.append(learner.step().cond.clone())
    return learner, conds


# Weak probing (cond up to 1e7-1e10, where the stopping rule's learner.tol lies below the solve's
# resolution eps cond and rounding decides the iteration), and a tol of 1e-13 (a review's cases:
# a solve from the bracket's own QR moved episodes from 8 to 30 and from 16 to 27 iterations).
@pytest.mark.parametrize("scale, tol, max_iterations, seed", [(1e-3, 1e-10, 40, 4), (1e-2, 1e-13, 30, 6)])
def test_value_iteration_gives_the_numbers_of_every_singular_value(monkeypatch, scale, tol, max_iterations, seed):
    kw = dict(scale=scale, tol=tol, max_iterations=max_iterations, seed=seed)
    ref, ref_conds = _learner(False, monkeypatch, **kw)
    got, got_conds = _learner(True, monkeypatch, **kw)
    assert bool(ref.converged.any())
    # the same solves (gels) and the same stopping decisions: the same bits
    assert torch.equal(got.iterations, ref.iterations)
    assert torch.equal(got.K, ref.K) and torch.equal(got.H, ref.H)
    mine, theirs = got.status_details(), ref.status_details()
    assert [d["message"] for d in mine] == [d["message"] for d in theirs]
    # an episode's last cond is found exactly: the singular values of the same system
    assert [d["cond"] for d in mine] == [d["cond"] for d in theirs]
    assert not any("cond_bounds" in d for d in mine)
    # the iterations before it report the bracket's estimate, within a factor f
    f = got.problem.nz * (got.problem.nz + 1) // 2
    early = torch.stack(got_conds[:2]) / torch.stack(ref_conds[:2])
    assert bool(((early >= 1 / f) & (early <= f)).all()) and not bool((early == 1).all())


def test_an_episode_held_since_an_earlier_record_reports_its_bounds(monkeypatch):
    """Its last record came from an iteration that did not end it (the updates after it backed
    off), so only the bracket is known: status_detail gives the estimate with ``cond_bounds``,
    which hold the exact cond of the same record."""
    def run(estimate: bool):
        monkeypatch.setattr(MultistepQLearner, "estimates_cond", lambda self: estimate and self.plain)
        batch = 8
        problem = tm.TrackingProblem(random_plants(batch, 3, 1, 1, 1.3, seed=3), sinusoid_reference(1), 1.0, 0.1,
                                     torch.linspace(0.5, 0.99, batch), 3)
        f = problem.nz * (problem.nz + 1) // 2
        learner = MultistepQLearner(problem, tm.LearnerSettings(samples=f + 10, max_iterations=25, beta=0.0),
                                    tm.Probing("gaussian", 0.5, batch, 1, seed=2))
        while not learner.done:
            learner.step()
        return learner
    ref, got = run(False), run(True)
    theirs, mine = ref.status_details(), got.status_details()
    assert [d["status"] for d in mine] == [d["status"] for d in theirs]
    bounded = [b for b, d in enumerate(mine) if "cond_bounds" in d]
    assert bounded and all(str(mine[b]["status"]) == "held_gain" for b in bounded)
    for b in bounded:
        lo, hi = mine[b]["cond_bounds"]
        assert lo <= theirs[b]["cond"] <= hi and lo <= mine[b]["cond"] <= hi
