"""Dotted-key overrides: one function for the CLI, the report, compare, online and noise study."""

import re
from pathlib import Path

import pytest

from torch_msql.errors import ConfigError
from torch_msql.run.config import apply_overrides, load_config

PAPER = Path(__file__).resolve().parents[2] / "configs" / "paper.yaml"


def test_override_sets_nested_keys_and_leaves_the_input_alone():
    base = load_config(PAPER)
    out = apply_overrides(base, ["learner.beta=0", "cost.gamma=0.5", "learner.exploration.signal=gaussian"])
    assert (out["learner"]["beta"], out["cost"]["gamma"]) == (0.0, 0.5)
    assert out["learner"]["exploration"]["signal"] == "gaussian"
    assert base["learner"]["beta"] == 4.0 and base["cost"]["gamma"] == 0.009
    assert apply_overrides(base, {"cost.Q": [[0.2]]})["cost"]["Q"] is not None


@pytest.mark.parametrize("override, message", [
    ("learner.betta=1", "did you mean 'beta'"),
    ("learner.beta", "expected KEY=VALUE"),
    ("cost.gamma=2", "outside (0, 1]"),
    ("learner.beta.x=1", "not a section"),
    ("learner.beta=[1", "not valid YAML"),
    ("plant.T='0.01'", "plant.T: expected a number, got the string '0.01' (write it without quotes)"),
    ("cost.Q=[['0.1']]", "cost.Q: expected numbers, got the string '0.1'"),
])
def test_bad_override_is_one_clear_config_error(override, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        apply_overrides(load_config(PAPER), [override])


def test_exponent_forms_yaml_reads_as_strings_are_numbers():
    """PyYAML (YAML 1.1) reads 1e-12 and 1.0e10 as strings; they are the numbers they spell."""
    out = apply_overrides(load_config(PAPER), ["learner.tol=1e-12", "plant.T=1.0e-4"])
    assert out["learner"]["tol"] == 1e-12 and out["plant"]["T"] == 1e-4
