"""learner.estimator: iv (instrumental variables) against the Riccati solution, with and without
measurement noise: exact on noise-free data, consistent (errors that fall with rows) where least
squares keeps its bias, and value iteration from K0 = 0 to a gain of small excess cost."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from torch_msql.errors import ConfigError
from torch_msql.learning.instruments import chained_rows, instruments
from torch_msql.learning.rollouts import collect
from torch_msql.run.build import build_learner, build_probing, build_problem
from torch_msql.run.config import apply_overrides, load_config
from torch_msql.system.evaluation import cost_horizon, cost_ratio, excited_windows

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
# The paper's plant at gamma 0.9, gaussian probing of 20% of the reference, one behaviour
# trajectory per iteration (the plant is stable under K = 0).
PAPER09 = ["learner.exploration.signal=gaussian", "learner.exploration.scale=0.2", "learner.exploration.segment=0"]
# An open-loop unstable plant of order 3 (eigenvalues 1.05, 0.9, 0.7), window N = 3, on the
# unstable preset's reference, weights and probing.
UNSTABLE3 = ["plant.A=[[1.05, 0.3, 0.0], [0.0, 0.9, 0.2], [0.0, 0.0, 0.7]]", "plant.B=[[0.0], [0.0], [1.0]]",
             "plant.C=[[1.0, 0.0, 0.0]]", "learner.window=3"]


def _build(name: str, overrides: list[str]):
    config = apply_overrides(load_config(CONFIGS / name), overrides)
    problem = build_problem(config)
    return problem, problem.ground_truth(), build_learner(config, problem, build_probing(config, problem))


def _one_solve(name: str, overrides: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
    """One value-iteration step (beta 0) from H* and K*: noise-free, its fixed point is H*.
    Returns the relative errors of K and H ``(batch,)``."""
    problem, truth, learner = _build(name, overrides + ["learner.beta=0"])
    learner.H, learner.K = truth.H.clone(), truth.K.clone()
    learner.step()
    rel = lambda a, b: (a - b).abs().flatten(1).amax(-1) / b.abs().flatten(1).amax(-1)  # noqa: E731
    return rel(learner.K, truth.K), rel(learner.H, truth.H)


def test_rows_chain_within_segments_only():
    """window_start rows follow each other inside a behaviour segment, never across a restart;
    the first N rows of each segment get no instruments."""
    problem, _, learner = _build("unstable.yaml", ["learner.samples=40", "learner.exploration.segment=8"])
    data, _, _ = collect("window_start", problem, learner.state, learner.k, learner.K, learner.probing, 40, 1,
                         segment=8)
    chain = chained_rows(data.z, 2, 1, 1)
    expected = torch.ones(40, dtype=torch.bool)
    expected[::8] = False                                         # 5 segments of 8 rows
    assert torch.equal(chain[0], expected)
    Z = instruments(data.z, learner.K, 2, 1, 1)
    used = Z.abs().sum(-1) > 0
    expected[1::8] = False                                        # and the second row of each
    assert torch.equal(used[0], expected)


def test_iv_is_exact_on_noise_free_data():
    """Noise-free, the Bellman equation holds exactly on every row, so the two-stage system is
    solved by H* too: both estimators return H* to rounding times the conditioning."""
    for estimator in ("lstsq", "iv"):
        K_err, H_err = _one_solve("paper_gamma09.yaml", PAPER09 + ["learner.samples=200",
                                                                 f"learner.estimator={estimator}"])
        assert float(K_err.max()) < 1e-9 and float(H_err.max()) < 1e-9, estimator


@pytest.mark.slow
def test_iv_is_consistent_where_least_squares_is_biased():
    """Measurement noise 1e-2 (1% of the reference): least squares stays about 30% off K* however
    many rows (errors in variables), the instrumental-variable error falls with the rows."""
    noisy = PAPER09 + ["noise.measurement=[1e-2, 1e-2, 1e-2, 1e-2, 1e-2]"]
    errors = {(est, rows): _one_solve("paper_gamma09.yaml", noisy + [f"learner.samples={rows}",
                                                                    f"learner.estimator={est}"])[0].median()
              for est in ("lstsq", "iv") for rows in (250, 1000)}
    assert errors["lstsq", 1000] > 0.2 and errors["lstsq", 1000] > 0.7 * errors["lstsq", 250]
    assert errors["iv", 1000] < 0.7 * errors["iv", 250]           # 1/sqrt(4) = 0.5 expected
    assert errors["iv", 1000] < 0.5 * errors["lstsq", 1000]


def test_iv_refuses_bursts():
    config = apply_overrides(load_config(CONFIGS / "unstable.yaml"),
                             ["learner.estimator=iv", "learner.exploration.schedule=bursts"])
    problem = build_problem(config)
    with pytest.raises(ConfigError, match="learner.estimator: iv"):
        build_learner(config, problem, build_probing(config, problem))


@pytest.mark.parametrize("method", ["identify", "critic", "bptt"])
def test_iv_is_refused_by_methods_that_do_not_use_it(method):
    config = apply_overrides(load_config(CONFIGS / "unstable.yaml"),
                             ["learner.estimator=iv", f"learner.method={method}"])
    problem = build_problem(config)
    with pytest.raises(ConfigError, match=f"learner.method {method} does not use it"):
        build_learner(config, problem, build_probing(config, problem))


@pytest.mark.slow
@pytest.mark.parametrize("name, overrides", [
    ("paper_gamma09.yaml", PAPER09 + ["learner.samples=400", "learner.max_iterations=10"]),
    ("unstable.yaml", UNSTABLE3 + ["learner.samples=400", "learner.max_iterations=15"]),
], ids=["paper_gamma09", "unstable_n3"])
def test_value_iteration_from_zero_under_noise_reaches_small_excess_cost(name, overrides):
    """Issue 13's bar: measurement noise 1e-3 of the reference, value iteration from K0 = 0,
    at most 4,000 rows and 30 iterations: J(K)/J(K*) - 1 <= 1e-2 (three noise draws)."""
    problem, truth, learner = _build(name, overrides + ["learner.estimator=iv", "learner.beta=4",
                                                        "noise.measurement=[1e-3, 1e-3, 1e-3]"])
    assert bool((learner.K == 0).all())
    while not learner.done:
        learner.step()
    assert learner.settings.samples <= 4000 and learner.iteration <= 30
    windows = excited_windows(problem, 64, seed=123)
    excess = cost_ratio(problem, learner.K, truth.K, windows, cost_horizon(problem.gamma)) - 1
    assert bool(torch.isfinite(excess).all()) and float(excess.max()) <= 1e-2, excess
