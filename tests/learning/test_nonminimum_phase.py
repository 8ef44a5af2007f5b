"""A stable eighth-order SISO plant with a non-minimum-phase zero, on which exact value iteration
from P^0 = 0 destabilizes the plant with its own second gain (issue 9, SPEC section 7).

The premise is shown from the model alone (the Riccati recursion of SPEC section 2 on the
discounted augmented system); the learner is then checked against it: one-step value iteration
(beta 0 and 1) diverges at the same gain and its message names what works, and what it names
(the hybrid method, policy iteration from a known stabilizing gain, a larger beta) reaches K*.
"""

import numpy as np
import pytest
import scipy.signal
import torch

import torch_msql as tm
from conftest import max_abs, sinusoid_reference
from torch_msql.learning.hybrid import HybridLearner
from torch_msql.learning.status import Status
from torch_msql.run.config import apply_overrides, resolve_config
from torch_msql.run.experiment import run_experiment
from torch_msql.system.evaluation import closed_loop_radius
from torch_msql.system.riccati import augmented_system

DT = torch.float64
GAMMA, WINDOW = 0.8, 8
# Explicit poles (four stable complex pairs r e^{+-i a}), zeros (-2.946 outside the unit circle)
# and gain of the transfer function y/u.
RADII, ANGLES = (0.393, 0.823, 0.784, 0.874), (2.524, 1.869, 1.661, 2.828)
ZEROS, GAIN = (-2.946, 0.876, 0.841, -0.528, 0.876, 0.173, -0.532), 1.638


def _problem() -> tm.TrackingProblem:
    poles = np.concatenate([np.multiply(RADII, np.exp(1j * np.array(ANGLES))),
                            np.multiply(RADII, np.exp(-1j * np.array(ANGLES)))])
    A, B, C, _ = scipy.signal.tf2ss(GAIN * np.poly(ZEROS), np.real(np.poly(poles)))
    plant = tm.LinearPlant(*(torch.tensor(M, dtype=DT)[None] for M in (A, B, C)))
    return tm.TrackingProblem(plant, sinusoid_reference(1), 1.0, 1.0, GAMMA, WINDOW)


def _exact_value_iteration(problem: tm.TrackingProblem, iterations: int) -> list[torch.Tensor]:
    """Gains ``K_X^j (1, m, n+q)``, j = 0..iterations, of model-based value iteration in the
    learner's numbering: ``K^0 = 0``, and from ``P^0 = 0`` (H^0 = 0)
    ``K^(j+1) = (R + g B1'P^j B1)^-1 g B1'P^j Tm``, ``P^(j+1)`` the discounted Riccati update."""
    Tm, B1, _, Pi = augmented_system(problem.plant.A, problem.plant.B, problem.plant.C,
                                     problem.exo.F, problem.exo.Cr, problem.Q)
    R, g = problem.R, GAMMA
    P = torch.zeros_like(Pi)
    gains = [torch.zeros_like(B1.mT)]
    for _ in range(iterations):
        G = R + g * B1.mT @ P @ B1
        gains.append(torch.linalg.solve(G, g * B1.mT @ P @ Tm))
        P = Pi + g * Tm.mT @ P @ Tm - g * g * Tm.mT @ P @ B1 @ torch.linalg.solve(G, B1.mT @ P @ Tm)
    return gains


def _learn(learner_cls, beta: float, max_iterations: int = 40, reuse: str = "none", **kwargs):
    """Documented settings: samples = features + 10, gaussian probing 0.05, seeded; one solve per
    collection (``reuse: none``) unless asked."""
    problem = _problem()
    nf = problem.nz * (problem.nz + 1) // 2
    settings = tm.LearnerSettings(beta=beta, samples=nf + 10, max_iterations=max_iterations, reuse=reuse)
    learner = learner_cls(problem, settings, tm.Probing("gaussian", 0.05, 1, 1, seed=0), **kwargs)
    while not learner.done:
        learner.step()
    truth = problem.ground_truth()
    return learner, float(max_abs(learner.K, truth.K)[0] / truth.K.abs().max()), problem


def test_exact_value_iteration_destabilizes_the_plant():
    """Model only: the plant is stable and non-minimum-phase, K^0 = K^1 = 0 keep it stable, K^2
    has closed-loop radius about 2.67 (read off the simulator's step with the window gain
    K_X M), and the recursion still converges to the stabilizing K*."""
    problem = _problem()
    A = problem.plant.A[0]
    assert float(torch.linalg.eigvals(A).abs().max()) < 1
    assert max(abs(z) for z in ZEROS) > 1
    M = problem.ground_truth().M
    gains = _exact_value_iteration(problem, 60)
    n = problem.plant.nstates
    radii = [float(torch.linalg.eigvals(A - problem.plant.B[0] @ K[0, :, :n]).abs().max()) for K in gains]
    via_window = [float(closed_loop_radius(problem, K @ M)[0]) for K in gains[:4]]
    assert via_window == pytest.approx(radii[:4], rel=1e-6)
    assert radii[0] < 1 and radii[1] < 1
    assert radii[2] > 2 and radii[3] > 2                  # 2.67, 3.33: destabilized by VI itself
    truth = problem.ground_truth()
    assert float(max_abs(gains[-1] @ M, truth.K)[0] / truth.K.abs().max()) < 1e-9
    assert radii[-1] < 1


def test_one_step_value_iteration_is_held_and_says_what_works():
    """One-step value iteration follows the model: K^2 destabilizes and its behaviour grows past
    the bound, so that gain is not adopted (learning/safety.py): H backs off towards the last
    kernel whose gain ran within the bound, where the one-step update keeps being refused (H_uu
    not positive definite). The run ends held_gain, not diverged; the held gain is no
    stabilizing one (growth within restarted pieces cannot show that), and the message names
    the hybrid method, policy iteration from a known stabilizing gain and a larger beta."""
    learner, _, problem = _learn(tm.MultistepQLearner, 0.0)
    detail = learner.status_details()[0]
    assert detail["status"] == Status.HELD_GAIN and detail["held"] > 1
    assert float(closed_loop_radius(problem, learner.K)[0]) > 1
    for key in ("learner.method: hybrid", "learner.method: policy_iteration", "stabilizing learner.initial_gain",
                "larger learner.beta"):
        assert key in detail["message"], detail["message"]


def test_backing_off_carries_beta_1_past_the_destabilizing_gain():
    """At beta 1 (diverged in iteration 3 before the safety layer) the held updates back off
    and value iteration goes on to K* within 1e-6."""
    learner, error, problem = _learn(tm.MultistepQLearner, 1.0)
    detail = learner.status_details()[0]
    assert detail["status"] == Status.OK and detail["held"] >= 1 and "not adopted" in detail["message"]
    assert error < 1e-6 and float(closed_loop_radius(problem, learner.K)[0]) < 1


@pytest.mark.parametrize("method", ["hybrid", "policy_iteration"])
def test_advised_methods_reach_K_star(method):
    """The plant is open-loop stable, so K^0 = 0 is a known stabilizing gain: the hybrid method
    (it evaluates K^0, finds it admissible and goes on by policy iteration) and policy iteration
    from it reach K* within 1e-6, at beta 1 where value iteration diverges."""
    cls = HybridLearner if method == "hybrid" else tm.PolicyIterationLearner
    learner, error, _ = _learn(cls, 1.0)
    assert learner.status() == [Status.OK]
    assert error < 1e-6


def test_kept_rows_skip_the_destabilizing_gain():
    """One-step value iteration swept to its fixed point on the kept rows (learner.reuse: all)
    never runs the intermediate gains of the recursion: noise-free, that fixed point is K*."""
    learner, error, problem = _learn(tm.MultistepQLearner, 0.0, reuse="all")
    assert learner.status() == [Status.OK] and int(learner.iteration) <= 5
    assert error < 1e-6 and float(closed_loop_radius(problem, learner.K)[0]) < 1


def test_default_beta_reaches_K_star():
    """At the documented beta 4 the multistep horizons carry value iteration past the
    destabilizing gain of the one-step recursion: ok, K within 1e-6 of K*."""
    learner, error, _ = _learn(tm.MultistepQLearner, 4.0)
    assert learner.status() == [Status.OK]
    assert error < 1e-6


@pytest.mark.slow
def test_following_the_advice_through_the_config(tmp_path):
    """The user's path: a state_space config at beta 0 ends held_gain, its message names
    `learner.method: hybrid`, and the same config with that key set reaches K* within 1e-6."""
    problem = _problem()
    l = problem.nz
    raw = {"name": "nmp", "plant": {"kind": "state_space", **{k: getattr(problem.plant, k)[0].tolist() for k in "ABC"}},
           "reference": {"kind": "sinusoid", "freq_hz": 50.0, "T": 1e-3}, "cost": {"Q": 1.0, "R": 1.0, "gamma": GAMMA},
           "learner": {"window": WINDOW, "beta": 0.0, "reuse": "none", "samples": l * (l + 1) // 2 + 10,
                       "max_iterations": 40},
           "evaluation": {"steps": 50}, "logging": {"tensorboard": False}}
    config = resolve_config(raw)
    first = run_experiment(config, tmp_path / "vi", echo=False)
    assert first["status"] == [Status.HELD_GAIN]
    assert "learner.method: hybrid" in first["status_detail"][0]["message"]
    second = run_experiment(apply_overrides(config, {"learner.method": "hybrid"}), tmp_path / "hybrid", echo=False)
    K_star = problem.ground_truth().K[0]
    assert second["status"] == [Status.OK]
    assert float((torch.tensor(second["K"][0], dtype=DT) - K_star).abs().max() / K_star.abs().max()) < 1e-6
