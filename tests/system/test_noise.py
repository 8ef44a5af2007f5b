"""Measurement noise and process disturbance: only in the learner's data, seeded, flagged.

Truths used: with K = 0 the inputs do not depend on y, so measurement noise changes exactly the
y entries of the data (by draws of the stated std) and nothing else; the evaluation rollout is
a pure function of K; K* (riccati.py) for the errors.
"""

import copy
import statistics

import pytest
import torch

import torch_msql.learning.rollouts as rollouts
from torch_msql.studies import noise_study
from torch_msql.run.build import build_ground_truth, build_learner, build_problem
from torch_msql.run.config import resolve_config
from torch_msql.system.evaluation import rollout
from torch_msql.system.noise import Noise

RAW = {
    "seed": 0,
    "plant": {"kind": "state_space", "A": [[1.1, 0.2], [0.0, 0.9]], "B": [[0.0], [1.0]],
              "C": [[1.0, 0.0]]},
    "reference": {"kind": "sinusoid", "freq_hz": 5.0, "T": 0.01},
    "cost": {"Q": 1.0, "R": 0.1, "gamma": 0.8},
    "learner": {"samples": 40, "max_iterations": 40,
                "exploration": {"schedule": "window_start", "signal": "gaussian", "scale": 0.5}},
    "logging": {"tensorboard": False},
}


def _config(**noise):
    raw = copy.deepcopy(RAW)
    raw["noise"] = noise
    return resolve_config(raw)


def _first_data(config):
    problem = build_problem(config)
    learner = build_learner(config, problem)
    data, _, _ = rollouts.collect("window_start", problem, learner.state, learner.k, learner.K,
                                  learner.probing, 40, 3)
    return problem, data


def _y_columns(problem):
    """Columns of z that hold y(k-1), ..., y(k-N)."""
    m, p, N = problem.plant.ninputs, problem.plant.noutputs, problem.window
    return list(range(m * N, m * N + p * N))


def test_measurement_noise_changes_only_y_in_the_data():
    sigma = 1e-3
    problem, clean = _first_data(_config())
    _, noisy = _first_data(_config(measurement=sigma))
    ys = _y_columns(problem)
    others = [c for c in range(clean.z.shape[-1]) if c not in ys]
    # K = 0: u does not depend on y, x does not depend on measurement noise
    assert torch.equal(clean.z[..., others], noisy.z[..., others])
    diff = (noisy.z[..., ys] - clean.z[..., ys]).flatten()
    assert 0.8 * sigma < float(diff.std()) < 1.2 * sigma
    assert abs(float(diff.mean())) < 0.2 * sigma
    assert not torch.equal(clean.cost, noisy.cost)              # the utility uses the measured y


def test_process_noise_moves_the_state_not_the_input():
    problem, clean = _first_data(_config())
    _, noisy = _first_data(_config(process=1e-3))
    m, N = problem.plant.ninputs, problem.window
    u_cols = list(range(m * N)) + [clean.z.shape[-1] - 1]
    assert torch.equal(clean.z[..., u_cols], noisy.z[..., u_cols])
    assert not torch.equal(clean.z[..., _y_columns(problem)], noisy.z[..., _y_columns(problem)])


def test_evaluation_is_noise_free():
    config = _config(measurement=0.1, process=0.1)
    problem = build_problem(config)
    assert problem.noise is not None
    K = build_ground_truth(problem).K
    noisy_problem = rollout(problem, K, 200)
    problem.noise = None
    assert torch.equal(noisy_problem.e, rollout(problem, K, 200).e)


def test_noise_is_seeded_and_apart_from_probing():
    _, a = _first_data(_config(measurement=1e-3))
    _, b = _first_data(_config(measurement=1e-3))
    _, c = _first_data(_config(measurement=1e-3, seed=12345))
    assert torch.equal(a.z, b.z) and not torch.equal(a.z, c.z)
    problem = build_problem(_config(measurement=1e-3))
    learner = build_learner(_config(measurement=1e-3), problem)
    # default noise seed is seed + 1, and a stream of its own: even under the probing's seed the
    # noise draws other numbers than the probing
    assert problem.noise.seed == learner.probing.seed + 1
    same_seed = Noise(1.0, 0.0, 1, seed=learner.probing.seed)
    assert not torch.equal(same_seed.measure(torch.zeros(1, 1)), learner.probing(0) / 0.5)
    assert build_problem(_config()).noise is None                  # zero noise: no generator at all


def test_noisy_episodes_are_flagged_and_the_clean_one_unharmed():
    """One batch: no noise, small, large. The clean episode converges to K* as alone; the noisy
    ones are never 'ok' with NaN: small noise ends not_converged near K*, large noise flagged."""
    config = _config(measurement=[0.0, 1e-6, 1e-1])
    config["learner"]["max_iterations"] = 15              # the clean episode converges in 12
    problem = build_problem(config)
    truth = build_ground_truth(problem)
    learner = build_learner(config, problem)
    while not learner.done:
        learner.step()
    status = learner.status()
    K_err = (learner.K - truth.K).abs().flatten(1).amax(-1)
    assert status[0] == "ok" and float(K_err[0]) < 1e-10
    assert status[1] == "not_converged" and float(K_err[1]) < 1e-2
    assert "measurement noise keeps dH from reaching tol" in learner.status_details()[1]["message"]
    assert status[2] in ("held_gain", "not_converged", "rank_deficient", "ill_conditioned")   # never diverged
    assert torch.isfinite(learner.H).all() and torch.isfinite(learner.K).all()


@pytest.mark.slow
def test_K_error_grows_with_noise():
    """Seeded runs of the study itself: the median K error increases with the noise level."""
    rows = noise_study.sweep(noise_study.plant_config("unstable"), "unstable", "value_iteration (lstsq)",
                             [1e-8, 1e-5], rows=40, replicas=2, max_iterations=15)
    errors = [r["K_error_median"] for r in rows]
    assert errors[0] < errors[1] and rows[0]["excess_median"] < rows[1]["excess_median"]
    assert all(sum(r["status"].values()) == 2 for r in rows)
    table = noise_study.format_table(rows, "level")
    assert table.count("\n| unstable | value_iteration (lstsq) |") == 1
    assert statistics.median(errors) > 0
