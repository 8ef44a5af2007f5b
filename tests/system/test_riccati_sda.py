"""The batched SDA ground truth (system/riccati.py) against scipy.linalg.solve_discrete_are."""

from __future__ import annotations

import pytest
import scipy.linalg
import torch

import torch_msql as tm
from torch_msql.system import riccati
from torch_msql.system.riccati import augmented_system, dare_check, sda_dare, solve_discounted_are

from conftest import random_plants, sinusoid_reference


def _dare(problem):
    p, e = problem.plant, problem.exo
    Tm, B1, _, Pi = augmented_system(p.A, p.B, p.C, e.F, e.Cr, problem.Q)
    root = problem.gamma.sqrt().reshape(-1, 1, 1)
    return root * Tm, root * B1, Pi, problem.R


def _scipy(a, b, q, r):
    return torch.stack([torch.as_tensor(scipy.linalg.solve_discrete_are(*(t[i].numpy() for t in (a, b, q, r))))
                        for i in range(a.shape[0])])


def _forward_bound(a, b, q, r, P, P_ref):
    """|P - P_ref| from both residuals and the conditioning of the DARE at P: to first order
    dP = L^-1(residual) with L(X) = X - Acl' X Acl (Acl the closed loop), so
    max|P - P_ref| <= ||L^-1||_2 d (|res| + |res_ref|) (d: the size; max| | <= 2-norm of the
    d x d matrix <= d max| |), with a factor 10 for the second-order terms."""
    d = a.shape[-1]
    bT = b.transpose(-1, -2)
    Acl = a - b @ torch.linalg.solve(r + bT @ P @ b, bT @ P @ a)
    norms = []
    for i in range(a.shape[0]):
        At = Acl[i].T
        L = torch.eye(d * d, dtype=a.dtype) - torch.kron(At, At)
        norms.append(torch.linalg.matrix_norm(torch.linalg.inv(L), ord=2))
    rel, _ = dare_check(a, b, q, r, P)
    rel_ref, _ = dare_check(a, b, q, r, P_ref)
    scale = P_ref.abs().flatten(1).amax(-1)
    return 10 * torch.stack(norms) * d * (rel + rel_ref) * scale


def _sweep(gamma, batch=64, check=True):
    plant = tm.LinearPlant.ups_inverter(Ro=torch.linspace(40.0, 60.0, batch).tolist())
    return tm.TrackingProblem(plant, tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4), 0.1, 0.001, gamma, 2, check=check)


@pytest.mark.parametrize("gamma", [0.009, 0.5, 0.99])
def test_sda_matches_scipy_on_the_sweep(gamma):
    a, b, q, r = _dare(_sweep(gamma))
    P, P_ref = sda_dare(a, b, q, r), _scipy(a, b, q, r)
    err = (P - P_ref).abs().flatten(1).amax(-1)
    assert bool((err <= _forward_bound(a, b, q, r, P, P_ref)).all())
    rel, radius = dare_check(a, b, q, r, P)
    assert bool((rel <= 1e-13).all()) and bool((radius < 1).all())


@pytest.mark.parametrize("n,m,p,radius", [(3, 1, 1, 0.95), (6, 3, 2, 1.1), (8, 2, 2, 1.1)])
def test_sda_matches_scipy_on_random_mimo_plants(n, m, p, radius):
    problem = tm.TrackingProblem(random_plants(16, n, m, p, radius, seed=n), sinusoid_reference(p), 1.0, 0.1, 0.9, n)
    a, b, q, r = _dare(problem)
    P, P_ref = sda_dare(a, b, q, r), _scipy(a, b, q, r)
    err = (P - P_ref).abs().flatten(1).amax(-1)
    assert bool((err <= _forward_bound(a, b, q, r, P, P_ref)).all())


def test_episodes_failing_the_checks_are_solved_by_scipy(monkeypatch):
    """SDA's answer for episode 2 spoiled: the checks catch it and scipy solves that one."""
    problem = _sweep(0.5, batch=4)
    real = riccati.sda_dare

    def spoiled(*args, **kw):
        X = real(*args, **kw).clone()
        X[2] = float("nan")
        return X

    monkeypatch.setattr(riccati, "sda_dare", spoiled)
    p, e = problem.plant, problem.exo
    Tm, B1, _, Pi = augmented_system(p.A, p.B, p.C, e.F, e.Cr, problem.Q)
    P, rel = solve_discounted_are(Tm, B1, Pi, problem.R, problem.gamma)
    a, b, q, r = _dare(problem)
    assert torch.isfinite(P).all()
    # Not bit for bit: the fallback and this test may form sqrt(gamma) Tm with different square
    # roots (torch's and NumPy's sqrt(0.5) differ in the last bit on some CPUs, 4e-14 in P). Two
    # solutions of DAREs an ulp apart agree to the forward bound of the DARE's conditioning.
    P_ref = _scipy(a[2:3], b[2:3], q[2:3], r[2:3])
    err = (P[2:3] - P_ref).abs().flatten(1).amax(-1)
    assert bool((err <= _forward_bound(a[2:3], b[2:3], q[2:3], r[2:3], P[2:3], P_ref)).all()), err
    assert float(rel[2]) <= 1e-8


def test_no_stabilizing_solution_still_names_the_episode():
    """gamma 1 with a rotation reference: w is neither stabilizable nor decaying, no stabilizing P."""
    from torch_msql.errors import RiccatiError
    problem = _sweep(1.0, batch=3, check=False)      # the problem's own check refuses gamma 1 first
    with pytest.raises(RiccatiError, match="episode 0"):
        problem.ground_truth()
