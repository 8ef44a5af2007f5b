"""Probing relative to the signals it excites: 1 V and 311 V references learn alike."""

from pathlib import Path

import pytest
import torch

from torch_msql.run.build import build_learner, build_probing, build_problem
from torch_msql.run.config import apply_overrides, load_config

ROOT = Path(__file__).resolve().parents[2]


def _relative_errors(config):
    problem = build_problem(config)
    truth = problem.ground_truth()
    learner = build_learner(config, problem)
    while not learner.done:
        learner.step()
    dK = float((learner.K - truth.K).abs().max() / truth.K.abs().max())
    dH = float((learner.H - truth.H).abs().max() / truth.H.abs().max())
    return learner.status()[0], dK, dH


def test_311_volts_reach_the_accuracy_of_1_volt():
    """configs/paper_gamma09.yaml at 1 V and at 311 V, exploration.scale untouched. Every signal of
    the 311 V run (x, u, y, w) is 311 times the 1 V run's, so the Bellman equations are the same
    up to rounding and the relative errors must agree (absolute probing diverged here: K error
    190, cond 2e17). The bound 1e-8 is what the stopping rule (tol 1e-10 relative on dH) leaves
    through features of condition about 1e7."""
    base = load_config(ROOT / "configs" / "paper_gamma09.yaml")
    one = _relative_errors(base)
    high = _relative_errors(apply_overrides(base, {"reference.amplitude": 311.0}))
    for status, dK, dH in (one, high):
        assert status == "ok"
        assert dK < 1e-8 and dH < 1e-8
    assert high[1] < 100 * max(one[1], 1e-12)


def test_relative_scale_follows_the_reference_and_absolute_stays_available():
    base = load_config(ROOT / "configs" / "paper_gamma09.yaml")
    config = apply_overrides(base, {"reference.amplitude": [1.0, 311.0]})
    problem = build_problem(config)
    relative = build_probing(config, problem)
    assert relative.scale.flatten().tolist() == pytest.approx([0.001, 0.311], rel=1e-12)
    absolute = build_probing(apply_overrides(config, {"learner.exploration.relative": False}), problem)
    assert absolute.scale.flatten().tolist() == [0.001, 0.001]
    # the signal itself is scaled per episode: the 311 V episode's probing is 311 times larger
    torch.testing.assert_close(relative(3)[1], 311.0 * relative(3)[0], rtol=1e-12, atol=0.0)


def test_zero_reference_keeps_the_scale_absolute():
    base = load_config(ROOT / "configs" / "paper_gamma09.yaml")
    config = apply_overrides(base, {"reference.amplitude": 0.0, "plant.x0": [1.0, 0.0]})
    probing = build_probing(config, build_problem(config))
    assert probing.scale.flatten().tolist() == [0.001]
