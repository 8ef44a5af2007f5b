"""The servo formulation's model side against independent truths: the minimal polynomial in closed
form, the error system against the filtered signals of the true plant, its Riccati solution
against scipy's, the controller against a plain loop, and the refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import torch

import torch_msql as tm
from torch_msql.errors import PlantError
from torch_msql.system.servo import (check_servo, error_initial_state, error_system, minimal_polynomial,
                                     servo_controller, servo_problem)
from torch_msql.system.tracking import tracking_ratio

DT = torch.float64


def _t(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=float), dtype=DT).unsqueeze(0)


@pytest.mark.parametrize("F, expected", [
    # a rotation by theta: z^2 - 2 cos(theta) z + 1
    (scipy.linalg.expm(np.array([[0.0, 0.7], [-0.7, 0.0]])), [1.0, -2 * math.cos(0.7)]),
    (np.eye(2), [-1.0]),                              # two constants: z - 1, not (z - 1)^2
    (np.array([[1.0, 1.0], [0.0, 1.0]]), [1.0, -2.0]),  # a ramp: (z - 1)^2
    (np.array([[0.9]]), [-0.9]),
])
def test_minimal_polynomial_closed_forms(F, expected):
    a = minimal_polynomial(_t(F))[0].numpy()
    # the coefficients are sums of products of entries of size 1: a few eps of rounding
    np.testing.assert_allclose(a, expected, rtol=0, atol=1e-12)


def test_minimal_polynomial_refuses_mixed_degrees():
    F = torch.stack([torch.eye(2, dtype=DT), torch.tensor([[1.0, 1.0], [0.0, 1.0]], dtype=DT)])
    with pytest.raises(PlantError, match="different degrees"):
        minimal_polynomial(F)


def _random_case(seed: int, n: int, m: int, p: int, sinusoid: bool):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A *= 0.95 / max(abs(np.linalg.eigvals(A)))
    B, C = rng.standard_normal((n, m)), rng.standard_normal((p, n))
    if sinusoid:
        F = scipy.linalg.expm(np.array([[0.0, 0.3], [-0.3, 0.0]]))
        Cr = rng.standard_normal((p, 2))
    else:
        F, Cr = np.eye(p), np.eye(p)
    return A, B, C, F, Cr


@pytest.mark.parametrize("seed, n, m, p, sinusoid", [(0, 3, 1, 1, True), (1, 4, 2, 2, False), (2, 3, 2, 1, True)])
def test_error_system_is_the_filtered_plant(seed, n, m, p, sinusoid):
    """Simulate the true plant from rest under a random input; filter u into v = phi(q) u and form
    e = y - Cr w; the error system driven by v from its initial state gives the same e."""
    A, B, C, F, Cr = _random_case(seed, n, m, p, sinusoid)
    a = minimal_polynomial(_t(F))[0].numpy()
    d = len(a)
    coeffs = np.concatenate([a, [1.0]])                  # a_0 ... a_{d-1}, a_d = 1
    rng = np.random.default_rng(seed + 10)
    steps = 60
    u = rng.standard_normal((steps, m))
    w0 = rng.standard_normal(F.shape[0])
    u[:d] = 0.0                 # the error system starts after d steps of zero input from rest
    x, w = np.zeros(n), w0.copy()
    e = []
    for k in range(steps):
        e.append(C @ x - Cr @ w)
        x, w = A @ x + B @ u[k], F @ w
    e = np.array(e)
    v = np.array([sum(coeffs[i] * u[k - d + i] for i in range(d + 1)) for k in range(d, steps)])
    Ae, Be, Ce = (M[0].numpy() for M in error_system(_t(A), _t(B), _t(C), _t(a)))
    s, _ = error_initial_state(_t(A), _t(C), _t(F), _t(Cr), _t(a), _t(np.zeros(n)), _t(w0))
    s = s[0].numpy()
    e_sys = []
    for k in range(steps - d):
        e_sys.append(Ce @ s)
        s = Ae @ s + Be @ v[k]
    scale = np.abs(e).max()
    np.testing.assert_allclose(np.array(e_sys), e[d:], rtol=0, atol=1e-11 * scale)


def _independent_error_system(A, B, C, a):
    """The error system written out again, for the Riccati check: state (xi, e[k-1..k-d])."""
    n, m = B.shape
    p, d = C.shape[0], len(a)
    Ce = np.hstack([C] + [-a[d - j] * np.eye(p) for j in range(1, d + 1)])
    Ae = np.zeros((n + p * d, n + p * d))
    Ae[:n, :n], Ae[n:n + p] = A, Ce
    for j in range(1, d):
        Ae[n + j * p:n + (j + 1) * p, n + (j - 1) * p:n + j * p] = np.eye(p)
    return Ae, np.vstack([B, np.zeros((p * d, m))]), Ce


def test_servo_truth_is_the_undiscounted_riccati_solution():
    """H*, K* of a servo problem at gamma 1: its P solves the DARE of the error system (scipy) and its
    state gain is scipy's, to a few eps times the conditioning of P."""
    plant = tm.LinearPlant.ups_inverter()
    ref = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4)
    problem = servo_problem(plant, ref, 0.1, 1e-3, 1.0, window=4)
    truth = problem.ground_truth()
    a = problem.servo.model.a[0].numpy()
    Ae, Be, Ce = _independent_error_system(plant.A[0].numpy(), plant.B[0].numpy(), plant.C[0].numpy(), a)
    P = scipy.linalg.solve_discrete_are(Ae, Be, Ce.T @ (0.1 * np.eye(1)) @ Ce, 1e-3 * np.eye(1))
    K_X = np.linalg.solve(1e-3 + Be.T @ P @ Be, Be.T @ P @ Ae)
    tol = 1e-9 * np.linalg.cond(P)                     # both solvers are backward stable
    np.testing.assert_allclose(truth.P[0].numpy(), P, rtol=0, atol=tol * np.abs(P).max())
    np.testing.assert_allclose(truth.K_X[0].numpy(), K_X, rtol=0, atol=tol * np.abs(K_X).max())


def _plain_loop(A, B, C, F, Cr, Ac, Bc, Cc, w0, steps):
    x, s, w = np.zeros(A.shape[0]), np.zeros(Ac.shape[0]), np.asarray(w0, float)
    e, r = [], []
    for _ in range(steps):
        y = C @ x
        u = Cc @ s
        e.append(y - Cr @ w), r.append(Cr @ w)
        x, s, w = A @ x + B @ u, Ac @ s + Bc @ np.concatenate([y, w]), F @ w
    return np.array(e), np.array(r)


def test_optimal_servo_controller_tracks_and_tracking_ratio_agrees():
    """K* of the inverter's error system, in the exported controller (internal model inside), closed
    around the true plant by a plain loop: the steady-state error is at rounding level, and the
    library's tracking_ratio says the same."""
    plant = tm.LinearPlant.ups_inverter()
    ref = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4)
    problem = servo_problem(plant, ref, 0.1, 1e-3, 1.0, window=4)
    K = problem.ground_truth().K
    Ac, Bc, Cc = (M[0].numpy() for M in servo_controller(K, 4, problem.servo.model.a, ref.Cr))
    A, B, C = (M[0].numpy() for M in (plant.A, plant.B, plant.C))
    e, r = _plain_loop(A, B, C, ref.F[0].numpy(), ref.Cr[0].numpy(), Ac, Bc, Cc, ref.w0[0].numpy(), 4000)
    tail = slice(2000, None)                          # 10 periods after a transient of ~50 samples
    ratio = np.sqrt((e[tail] ** 2).mean() / (r[tail] ** 2).mean())
    assert ratio <= 1e-12
    assert float(tracking_ratio(problem, K)[0]) <= 1e-12


@pytest.mark.slow
def test_lqt_tracking_ratio_matches_a_long_rollout():
    """The lqt loop's steady-state RMS(e)/RMS(r) (steady-state map, the window's Gramian over 100
    periods) against the plain rollout of the paper's K* over 10 periods after 2000 samples of
    transient (radius 0.89: 1e-100 of it is left)."""
    plant = tm.LinearPlant.ups_inverter()
    ref = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4)
    problem = tm.TrackingProblem(plant, ref, 0.1, 1e-3, 0.5, 2)
    K = problem.ground_truth().K
    out = tm.rollout(problem, K, 4000)
    e, r = out.e[0, 2000:].numpy(), out.r[0, 2000:].numpy()
    plain = np.sqrt((e ** 2).mean() / (r ** 2).mean())
    # both average whole periods (200 samples each) of a settled loop: equal to rounding
    assert abs(float(tracking_ratio(problem, K)[0]) - plain) <= 1e-9 * plain


@pytest.mark.parametrize("A, B, C, F, match", [
    # p = 2 > m = 1: a cart's position and velocity as two tracked outputs, one force
    ([[1.0, 0.1], [0.0, 0.95]], [[0.0], [0.1]], [[1.0, 0.0], [0.0, 1.0]], [[1.0, 0.0], [0.0, 1.0]],
     "p = 2 outputs and m = 1 inputs; track at most 1 outputs.*leaving outputs y2 untracked"),
    # G(z) = 0.5/(z - 0.5) - 0.2/(z - 0.8) vanishes at z = 1, the eigenvalue of a set point's F
    ([[0.5, 0.0], [0.0, 0.8]], [[0.5], [0.2]], [[1.0, -1.0]], [[1.0]], "transmission zero at lambda = 1"),
    # the unstable mode 1.2 does not show in y
    ([[1.2, 0.0], [0.0, 0.5]], [[1.0], [1.0]], [[0.0, 1.0]], [[1.0]], r"not detectable.*lambda = 1\.2"),
])
def test_servo_refusals(A, B, C, F, match):
    with pytest.raises(PlantError, match=match):
        check_servo(_t(A), _t(B), _t(C), _t(F))
