"""The method's checks where the method lives: the Python API refuses what a config refuses, with
the same one-line message, and takes the inputs a new user hands it (float32, NumPy)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch

import torch_msql as tm
from torch_msql import threads
from torch_msql.errors import ConfigError, MsqlInputError
from torch_msql.run.build import build_problem
from torch_msql.run.config import apply_overrides, resolve_config

A, B, C = [[0.9, 0.2], [0.0, 0.7]], [[0.0], [1.0]], [[1.0, 0.0]]     # observability index 2
CONFIG = {"name": "api", "plant": {"kind": "state_space", "A": A, "B": B, "C": C},
          "reference": {"kind": "sinusoid", "freq_hz": 5.0, "T": 0.01},
          "cost": {"Q": 1.0, "R": 0.1, "gamma": 0.8}, "learner": {"samples": 30},
          "logging": {"tensorboard": False}}


def _api(plant=(A, B, C), gamma=0.8, window=2, samples=30):
    """What a ten-line script does with the same numbers as CONFIG."""
    problem = tm.TrackingProblem(tm.LinearPlant(*(torch.tensor(M, dtype=torch.float64) for M in plant)),
                                 tm.Exosystem.sinusoid(5.0, 1.0, 0.0, 0.01), 1.0, 0.1, gamma, window)
    probing = tm.Probing("paper", 0.001, problem.batch, 1, seed=0)
    return tm.MultistepQLearner(problem, tm.LearnerSettings(samples=samples), probing)


# (id, the script's arguments, the config's overrides, fragment of the message)
CASES = [
    ("window-short", dict(window=1), {"learner.window": 1},
     "learner.window: 1 is shorter than the observability index 2"),
    ("unobservable", dict(plant=(A, B, [[0.0, 1.0]])), {"plant.C": [[0.0, 1.0]]}, "plant: (A, C) is not observable"),
    ("not-stabilizable", dict(plant=([[1.2, 0.0], [0.0, 0.5]], B, [[1.0, 1.0]])),
     {"plant.A": [[1.2, 0.0], [0.0, 0.5]], "plant.C": [[1.0, 1.0]]}, "plant: (A, B) is not stabilizable"),
    ("gamma-one", dict(gamma=1.0), {"cost.gamma": 1.0}, "cost.gamma: sqrt(gamma) F is not stable"),
    ("samples-few", dict(samples=10), {"learner.samples": 10}, "learner.samples: 10 rows cannot determine the 28"),
]


@pytest.mark.parametrize("script,overrides,fragment", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_script_and_config_get_the_same_one_line_error(script, overrides, fragment):
    with pytest.raises(MsqlInputError) as from_script:
        _api(**script)
    with pytest.raises(MsqlInputError) as from_config:
        build_problem(apply_overrides(resolve_config(CONFIG), [f"{k}={v}" for k, v in overrides.items()]))
    assert fragment in str(from_script.value) and "\n" not in str(from_script.value)
    assert str(from_script.value) == str(from_config.value)
    assert type(from_script.value) is type(from_config.value)


def test_learner_settings_defaults_take_enough_rows_and_too_few_are_refused():
    """A third-order plant with window 3 has l = 9, 45 unknowns. LearnerSettings() (samples None)
    takes the unknowns plus 10 rows and learns K*; 30 rows asked for are refused in one line."""
    rng = np.random.default_rng(0)
    plant = tm.LinearPlant(0.5 * np.eye(3) + 0.1 * rng.standard_normal((3, 3)), rng.standard_normal((3, 1)),
                           rng.standard_normal((1, 3)))
    problem = tm.TrackingProblem(plant, tm.Exosystem.sinusoid(5.0, 1.0, 0.0, 0.01), 1.0, 0.1, 0.8, 3)
    assert problem.nz == 9
    probing = tm.Probing("gaussian", 0.05, 1, 1, seed=0)
    with pytest.raises(ConfigError, match=r"learner.samples: 30 rows cannot determine the 45 unknowns"):
        tm.MultistepQLearner(problem, tm.LearnerSettings(samples=30), probing)
    learner = tm.MultistepQLearner(problem, tm.LearnerSettings(max_iterations=200), probing)
    assert learner.settings.samples == 55
    while not learner.done:
        learner.step()
    K_star = problem.ground_truth().K
    assert learner.status() == ["ok"]
    assert float((learner.K - K_star).abs().max() / K_star.abs().max()) <= 1e-6


def test_float32_plant_is_computed_in_float64_and_learns_K_star():
    """A plant from float32 tensors (torch.tensor's default) with a float64 reference: the problem
    computes in float64 and value iteration reaches the K* of those same (float32) numbers."""
    plant64 = tm.LinearPlant.ups_inverter()
    plant32 = tm.LinearPlant(plant64.A.float(), plant64.B.float(), plant64.C.float())
    ref = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4)
    problem = tm.TrackingProblem(plant32, ref, 0.1, 0.001, 0.009, 2)
    assert problem.plant.A.dtype == problem.x0.dtype == torch.float64
    exact = tm.TrackingProblem(tm.LinearPlant(*(M.double() for M in (plant32.A, plant32.B, plant32.C))), ref,
                               0.1, 0.001, 0.009, 2)
    learner = tm.MultistepQLearner(problem, tm.LearnerSettings(), tm.Probing("paper", 0.001, 1, 1, seed=0))
    while not learner.done:
        learner.step()
    K_star = exact.ground_truth().K
    assert learner.status() == ["ok"]
    assert float((learner.K - K_star).abs().max() / K_star.abs().max()) < 1e-8


def test_float16_and_a_mismatched_probing_are_refused_in_one_line():
    plant = tm.LinearPlant.ups_inverter()
    with pytest.raises(ConfigError, match=r"^A: dtype torch.float16 is not supported"):
        tm.LinearPlant(plant.A.half(), plant.B, plant.C)
    problem = tm.TrackingProblem(plant, tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4), 0.1, 0.001, 0.009, 2)
    with pytest.raises(ConfigError, match=r"probing: dtype torch.float32 differs from the problem's torch.float64"):
        tm.MultistepQLearner(problem, tm.LearnerSettings(), tm.Probing("paper", 0.001, 1, 1, seed=0,
                                                                     dtype=torch.float32))


def test_from_continuous_takes_numpy_arrays_and_refuses_a_string_period():
    """Zero-order hold of NumPy matrices, against scipy's exponential of Van Loan's block matrix."""
    Ac, Bc, Cm, T = np.array([[0.0, 1.0], [-2.0, -0.5]]), np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]]), 0.01
    plant = tm.LinearPlant.from_continuous(Ac, Bc, Cm, T)
    block = scipy.linalg.expm(np.block([[Ac, Bc], [np.zeros((1, 3))]]) * T)
    # torch's matrix_exp meets scipy's expm (and the Taylor series) only to 3e-9 relative on this
    # small block (torch 2.x, float64); a wrong period or matrix is off by 1e-2 or more
    np.testing.assert_allclose(plant.A[0].numpy(), block[:2, :2], rtol=1e-8, atol=0)
    np.testing.assert_allclose(plant.B[0].numpy(), block[:2, 2:], rtol=1e-8, atol=0)
    same = tm.LinearPlant.from_continuous(*(torch.tensor(M) for M in (Ac, Bc, Cm)), T)
    assert torch.equal(plant.A, same.A) and torch.equal(plant.B, same.B)
    assert plant.A.dtype == torch.float64 and plant.sampling_period == T
    for build in (lambda: tm.LinearPlant.from_continuous(Ac, Bc, Cm, "0.01"),
                  lambda: tm.LinearPlant.ups_inverter(T="0.01"),
                  lambda: tm.Exosystem.sinusoid(50.0, 1.0, 0.0, T="0.01")):
        with pytest.raises(ConfigError, match=r"^T: expected numbers, got str '0.01'$"):
            build()


@pytest.fixture
def fresh_threads(monkeypatch):
    """torch at 2 threads as if torch_msql had just been imported, no thread variables set."""
    before = torch.get_num_threads()
    for name in threads.ENVIRONMENT:
        monkeypatch.delenv(name, raising=False)
    torch.set_num_threads(2)
    monkeypatch.setattr(threads, "_AT_IMPORT", 2)
    monkeypatch.setattr(threads, "_chosen", False)
    yield
    torch.set_num_threads(before)


def test_the_first_learner_applies_the_command_lines_one_thread(fresh_threads):
    _api()
    assert torch.get_num_threads() == threads.DEFAULT_THREADS == 1


def test_threads_the_user_chose_are_left_alone(fresh_threads):
    torch.set_num_threads(3)
    _api()
    assert torch.get_num_threads() == 3
