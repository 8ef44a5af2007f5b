"""Probing drawn for many steps at once (Probing.grid, as the fused collection draws it) gives
exactly the numbers of the step-by-step calls: the keyed draws are a function of (seed, episode,
step) alone, and the paper's signal of k alone."""

from __future__ import annotations

import pytest
import torch

import torch_msql as tm


@pytest.mark.parametrize("signal", ["paper", "gaussian", "none"])
@pytest.mark.parametrize("batch, m", [(1, 1), (5, 2), (37, 3)])
def test_grid_equals_the_calls_step_by_step(signal, batch, m):
    scale = torch.linspace(0.5, 2.0, batch)
    probing = tm.Probing(signal, scale, batch, m, seed=7, episodes=torch.arange(batch) * 3 + 11)
    steps = torch.tensor([[0, 1, 2, 3], [17, 250, 4096, 5], [9, 10, 11, 12]])
    grid = probing.grid(steps)
    assert grid.shape == (batch, 3, 4, m)
    for i in range(steps.shape[0]):
        for j in range(steps.shape[1]):
            assert torch.equal(grid[:, i, j], probing(int(steps[i, j])))
    if signal == "gaussian":     # and the draws are normal ones, not a constant
        assert float(grid.std()) > 0.1


@pytest.mark.parametrize("signal", ["paper", "gaussian"])
def test_a_scale_per_input_scales_each_input_channel_alone(signal):
    """``(batch, m)`` scales (the inputs' natural sizes): channel c is the unit-scale probing of
    channel c times its own scale, on every episode, in the grid as in the calls."""
    batch, m = 3, 2
    scale = torch.tensor([[1.0, 1e3], [2.0, 5e4], [0.5, 1e-4]], dtype=torch.float64)
    unit = tm.Probing(signal, 1.0, batch, m, seed=3)
    probing = tm.Probing(signal, scale, batch, m, seed=3)
    steps = torch.arange(20).reshape(4, 5)
    assert torch.allclose(probing.grid(steps), unit.grid(steps) * scale.reshape(batch, 1, 1, m), rtol=1e-15, atol=0)
    assert torch.equal(probing(7), probing.grid(torch.tensor(7)))


def test_input_scale_sets_the_probing_in_input_units():
    """learner.exploration.input_scale: the probing is scale times each input's natural size,
    not a fraction of the reference; a size per input must match the plant's inputs."""
    from torch_msql.errors import ConfigError
    from torch_msql.run.build import build_probing, build_problem
    from torch_msql.studies import physical_plants
    config = physical_plants.config("cruise_control", {"learner.exploration.input_scale": 500.0})
    problem = build_problem(config)
    probing = build_probing(config, problem)
    assert torch.allclose(probing.scale, torch.tensor([[0.05 * 500.0]], dtype=torch.float64))
    relative = build_probing(physical_plants.config("cruise_control"), problem)
    assert torch.allclose(relative.scale, torch.tensor([[0.05 * 10.0]], dtype=torch.float64))   # 10 m/s
    wrong = physical_plants.config("cruise_control", {"learner.exploration.input_scale": [1.0, 2.0]})
    with pytest.raises(ConfigError, match="input_scale: gives 2 sizes but the plant has m = 1"):
        build_probing(wrong, build_problem(wrong))
