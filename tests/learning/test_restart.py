"""Decaying and constant references: the restart keeps the reference and the plant consistent."""

import pytest
import torch

from torch_msql.run.build import build_learner, build_problem
from torch_msql.run.config import resolve_config

STABLE2 = {"kind": "state_space", "A": [[0.8, 0.3], [-0.2, 0.6]], "B": [[0.0], [1.0]], "C": [[1.0, 0.0]]}


def _config(F, gamma, **learner):
    return resolve_config({
        "plant": STABLE2, "reference": {"kind": "exosystem", "F": F, "w0": [1.0], "Cr": [[1.0]]},
        "cost": {"Q": 1.0, "R": 1.0, "gamma": gamma},
        "learner": {"window": 2, "samples": 31, "max_iterations": 100,
                    "exploration": {"signal": "gaussian", "scale": 0.05}, **learner},
        "logging": {"tensorboard": False, "progress": "never"}})


@pytest.mark.parametrize("F, gamma", [
    ([[0.9]], 0.8),     # w -> 0 over the iterations when only x restarted: K error 2.5e78
    ([[0.5]], 1.0),     # the same, faster: an internal _LinAlgError (exit 1)
    ([[1.0]], 0.8),     # F = I, a constant reference
])
def test_decaying_and_constant_references_learn_k(F, gamma):
    config = _config(F, gamma)
    problem = build_problem(config)
    truth = problem.ground_truth()
    learner = build_learner(config, problem)
    while not learner.done:
        learner.step()
    assert learner.status() == ["ok"]
    assert float((learner.K - truth.K).abs().max()) < 1e-6 * float(truth.K.abs().max())


def test_restart_puts_the_reference_back_with_the_plant():
    config = _config([[0.9]], 0.8)
    problem = build_problem(config)
    learner = build_learner(config, problem)
    learner.step()
    learner.restart_behaviour()
    # N = 2 warm-up steps from x0 and w0: w = F^2 w0, whatever the iterations before did
    torch.testing.assert_close(learner.state.w, torch.full((1, 1), 0.81, dtype=torch.float64))
    # the window's reference entry w[k - N] is w0 again, as at the start
    fresh = build_learner(config, problem)
    torch.testing.assert_close(problem.zp(learner.state)[..., -1], problem.zp(fresh.state)[..., -1])
