"""The ``threads`` key: checked at the boundary and applied by the driver at start-up."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from torch_msql.errors import ConfigError
from torch_msql.run.config import apply_overrides, load_config
from torch_msql.run.experiment import run_experiment

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "paper.yaml"


def test_default_is_one_thread_and_negative_is_refused():
    assert load_config(CONFIG)["threads"] == 1
    with pytest.raises(ConfigError, match="threads"):
        apply_overrides(load_config(CONFIG), ["threads=-1"])


def test_driver_sets_the_threads(tmp_path):
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        config = apply_overrides(load_config(CONFIG), ["threads=1", "logging.tensorboard=false",
                                                       "learner.max_iterations=1"])
        run_experiment(config, tmp_path / "run", echo=False)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
