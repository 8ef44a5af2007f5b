"""Rank from precision, exact invariants against weak directions, convergence on the determined
part, and float32 said plainly (issue 9). Truth: the model-based Riccati solution
(problem.ground_truth()), closed-form invariants of the exosystem, and constructed matrices."""

import copy
import math

import torch

import torch_msql as tm
from plant_suite import relative_K_error
from torch_msql.learning.features import kernel_to_theta
from torch_msql.learning.identifiability import exact_invariants, exosystem_invariants
from torch_msql.learning.lstsq import rank_cutoff, solve_bellman_lstsq
from torch_msql.learning.monitor import EpisodeMonitor
from torch_msql.learning.status import Status, resolve

DT = torch.float64


def _rotation(a):
    return [[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]]


def _two_harmonics(r1=1.0, r2=0.5):
    F = torch.block_diag(torch.tensor(_rotation(0.3), dtype=DT), torch.tensor(_rotation(0.7), dtype=DT))
    return tm.Exosystem(F[None], torch.tensor([[0.0, r1, 0.0, r2]], dtype=DT),
                        torch.tensor([[[1.0, 0.0, 1.0, 0.0]]], dtype=DT))


def _unstable_third_order(seed=10):
    """A random open-loop unstable (spectral radius 1.1) third-order SISO plant, well observable."""
    g = torch.Generator().manual_seed(seed)
    while True:
        A = torch.randn(3, 3, generator=g, dtype=DT)
        A = A / torch.linalg.eigvals(A).abs().max() * 1.1
        B = torch.randn(3, 1, generator=g, dtype=DT)
        C = torch.randn(1, 3, generator=g, dtype=DT)
        if torch.linalg.cond(torch.cat([C @ torch.linalg.matrix_power(A, k) for k in range(3)])) < 1e4:
            return tm.LinearPlant(A[None], B[None], C[None])


def _learn(problem, dtype=DT, **settings):
    l = problem.nz
    st = tm.LearnerSettings(**{"samples": l * (l + 1) // 2 + 10, "max_iterations": 60, **settings})
    learner = tm.MultistepQLearner(problem, st, tm.Probing("gaussian", 0.05, problem.batch,
                                                           problem.plant.ninputs, seed=0, dtype=dtype))
    while not learner.done:
        learner.step()
    return learner


def test_two_harmonics_unstable_plant_at_default_rank_settings():
    """Issue 9's case, our own plant: open-loop unstable, n = 3, two harmonics (q = 4), window 3,
    gamma 0.8, gaussian probing 0.05, samples = features + 10, defaults otherwise. The previous
    defaults (rank_rtol 1e-10, dH on all of H) ended not_converged after 60 iterations here."""
    problem = tm.TrackingProblem(_unstable_third_order(), _two_harmonics(), 1.0, 0.1, 0.8, 3)
    truth = problem.ground_truth()
    learner = _learn(problem)
    detail = learner.status_details()[0]
    assert detail["status"] == Status.OK, detail["message"]
    assert relative_K_error(problem, learner.K, truth.K) < 1e-6
    # the one exact invariant, listed: each harmonic keeps its amplitude
    assert detail["invariants"] == 1 and detail["undetermined"] == 1
    listed = detail["undetermined_directions"][0]
    assert all(f"w{c}(k-3)^2" in listed for c in range(1, 5)), listed
    assert "undetermined along 1 direction" in detail["message"]


def test_rank_cutoff_keeps_weak_directions_and_drops_exact_ones():
    """A constructed system with singular values 1, ..., 1e-11 (real, weakly excited) and 0:
    the cut-off from precision keeps 1e-11 and recovers theta along it; a fixed rtol 1e-10
    would count it as lost."""
    g = torch.Generator().manual_seed(0)
    rows, f = 40, 6
    U, _ = torch.linalg.qr(torch.randn(rows, f, generator=g, dtype=DT))
    V, _ = torch.linalg.qr(torch.randn(f, f, generator=g, dtype=DT))
    s = torch.tensor([1.0, 0.5, 0.2, 0.1, 1e-11, 0.0], dtype=DT)
    Phi = (U * s) @ V.T
    theta = V[:, :5] @ torch.tensor([1.0, -2.0, 0.5, 1.5, 1.0], dtype=DT)   # no null component
    Y = Phi @ theta
    res = solve_bellman_lstsq(Phi[None], Y[None], ninputs=1, weak=True)
    assert int(res.rank[0]) == 5
    # reported as weak, with its excitation (relative singular value of the equilibrated system
    # the solver sees, so of the order of the constructed 1e-11) and its direction
    assert 1e-12 < float(res.weak_size[0, 0]) < 1e-10
    assert abs(float(res.weak[0, :, 0] @ V[:, 4])) > 0.9          # 0.95: equilibration tilts it
    assert not torch.isfinite(res.weak_size[0, 1:]).any()
    # error along the weak direction: eps max(rows, f) / 1e-11 relative at most
    bound = float(rank_cutoff(torch.ones(1, 1, dtype=DT), rows, f)[0, 0]) / 1e-11 * float(theta.norm())
    assert float((res.theta[0] - theta).norm()) <= bound < 1e-2
    old = solve_bellman_lstsq(Phi[None], Y[None], rank_rtol=1e-10, ninputs=1)
    assert int(old.rank[0]) == 4
    assert float((old.theta[0] - theta).norm()) > 0.1                       # lost along v5


def test_exosystem_invariants_in_closed_form():
    """q = 4 two harmonics: one invariant, r2^2 (w1^2 + w2^2) - r1^2 (w3^2 + w4^2); one harmonic:
    none (w1^2 + w2^2 = c alone is no null direction without a constant feature); a constant
    two-dimensional w (F = I): two (all three quadratic w features are proportional)."""
    r1, r2 = 1.0, 0.5
    exo = _two_harmonics(r1, r2)
    l, offset = 6, 1                         # z = [a; w1..w4; b]: w starts at index 1
    E = exosystem_invariants(exo.F, exo.w0, l, offset)[0]
    E = E[:, E.abs().sum(0) > 0]
    assert E.shape[1] == 1
    S = torch.zeros(l, l, dtype=DT)
    for c, coef in zip(range(4), (r2**2, r2**2, -r1**2, -r1**2)):
        S[offset + c, offset + c] = coef
    expected = kernel_to_theta(S)
    cos = float((E[:, 0] @ expected).abs() / expected.norm())
    assert cos > 1 - 1e-12
    one = tm.Exosystem.sinusoid(50.0, 1.0, 0.3, 1e-3)
    assert not exosystem_invariants(one.F, one.w0, 4, 1).abs().sum() > 0
    const = exosystem_invariants(torch.eye(2, dtype=DT)[None], torch.tensor([[1.0, 2.0]], dtype=DT), 4, 1)[0]
    assert int((const.abs().sum(0) > 0).sum()) == 2


def test_redundant_window_is_an_exact_invariant_and_ok():
    """p = 2, n = 3, window 2: pN = 4 > n, so the outputs in zp satisfy one linear relation with
    the inputs on every row. It is found at rounding level from the data, turned into exact
    invariants (its products with every entry of z), removed by minimum norm; K matches K* on
    every window the loop can produce, and the status is ok."""
    g = torch.Generator().manual_seed(3)
    A = torch.randn(3, 3, generator=g, dtype=DT)
    A = A / torch.linalg.eigvals(A).abs().max() * 0.8
    plant = tm.LinearPlant(A[None], torch.randn(1, 3, 1, generator=g, dtype=DT),
                           torch.randn(1, 2, 3, generator=g, dtype=DT))
    ref = tm.Exosystem(tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-3).F, torch.tensor([[0.0, 1.0]], dtype=DT),
                       torch.tensor([[[1.0, 0.0], [0.0, 1.0]]], dtype=DT))
    problem = tm.TrackingProblem(plant, ref, 1.0, 0.1, 0.8, 2)
    truth = problem.ground_truth()
    learner = _learn(problem)
    detail = learner.status_details()[0]
    assert detail["status"] == Status.OK, detail["message"]
    assert int(learner.invariants.linear[0]) == 1
    assert detail["invariants"] >= problem.nz - 1        # the relation times each entry of z
    assert relative_K_error(problem, learner.K, truth.K) < 1e-6


def test_linear_relation_in_u_k_is_not_an_invariant():
    """u[k] identically zero (no probing, K = 0) is missing excitation, not structure."""
    z = torch.randn(1, 30, 4, generator=torch.Generator().manual_seed(0), dtype=DT)
    z[..., -1] = 0.0
    inv = exact_invariants(z, torch.zeros(1, 10, 0, dtype=DT), ninputs=1)
    assert int(inv.count[0]) == 0


def test_not_converged_names_causes_that_are_present(paper_problem):
    learner = _learn(paper_problem, max_iterations=2, samples=30)
    message = learner.status_details()[0]["message"]
    assert learner.status() == [Status.NOT_CONVERGED]
    assert "learner.max_iterations 2" in message and "stopping rule" in message and "max|dH|" in message
    assert "noise" not in message                       # there is none in this config


def test_diverged_advice_names_what_works():
    """From iteration 2 on the advice is a larger initial kernel, the hybrid method, or policy
    iteration from a stabilizing gain; in iteration 1 it is the initial gain (K^0)."""
    labels = ["u(k-1)", "y(k-1)", "w1(k-1)", "u(k)"]
    monitor = EpisodeMonitor(2, 10, torch.ones(2, dtype=DT), 1e6, labels)
    monitor.fault[:] = 2                                 # DIVERGED
    monitor.iteration = torch.tensor([3, 1])
    statuses = resolve(2, monitor.flags(torch.zeros(2, dtype=torch.bool), cond_limit=1e12))
    later, first = monitor.details(statuses, tol=1e-10, cond_limit=1e12, max_iterations=50)
    assert later["status"] == first["status"] == Status.DIVERGED
    for key in ("learner.initial_kernel", "learner.method: hybrid", "learner.method: policy_iteration",
                "stabilizing learner.initial_gain"):
        assert key in later["message"]
    assert "window_start" not in later["message"] and "smaller learner.beta" not in later["message"]
    assert "initial gain K^0" in first["message"] and "learner.initial_gain" in first["message"]


def test_float32_is_said_plainly(paper_problem):
    """The paper's experiment in float32: the probing's part of the targets is below float32's
    resolution, so the learner stops as precision_limited, says so and names float64 (it used to
    run on to K 100% off, not_converged, blaming measurement noise). The same in float64 is ok."""
    truth = paper_problem.ground_truth()
    f32 = _learn(copy.deepcopy(paper_problem).to(torch.float32), dtype=torch.float32, samples=30, max_iterations=10)
    detail = f32.status_details()[0]
    assert detail["status"] == Status.PRECISION_LIMITED
    assert "float32 cannot resolve" in detail["message"] and "dtype: float64" in detail["message"]
    assert "noise" not in detail["message"]
    assert f32.tolerance() >= 1000 * torch.finfo(torch.float32).eps        # one it can reach
    f64 = _learn(paper_problem, samples=30, max_iterations=10)
    assert f64.status() == [Status.OK]
    assert float((f64.K - truth.K).abs().max()) < 1e-6
