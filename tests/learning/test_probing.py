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
