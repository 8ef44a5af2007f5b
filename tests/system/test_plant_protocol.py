"""The plant protocol: LinearPlant behind the reset/step adapter learns what LinearPlant learns."""

import pytest
import torch

import torch_msql as tm
from conftest import learn, max_abs, random_plants, sinusoid_reference
from torch_msql.errors import PlantError
from torch_msql.system.protocol import BlackBoxPlant, LinearSimulator, Plant, can_branch


@pytest.mark.parametrize("schedule", ["bursts", "every_step", "window_start"])
def test_linear_plant_behind_the_protocol_learns_the_same_gain(schedule):
    """Same data, same arithmetic: the adapter (x = the last measured y, one trajectory per
    episode; window_start branching sequentially through save/restore) gives the gain of the
    batched simulator, to rounding."""
    plant = random_plants(2, 2, 1, 1, 0.9, seed=1)
    ref = sinusoid_reference(1)
    direct = learn(tm.TrackingProblem(plant, ref, 0.1, 0.001, 0.5, 2), schedule=schedule, max_iterations=3)
    boxed = learn(tm.TrackingProblem(BlackBoxPlant(LinearSimulator(plant)), ref, 0.1, 0.001, 0.5, 2),
                  schedule=schedule, max_iterations=3)
    assert direct.iteration == boxed.iteration == 3
    assert max_abs(direct.K, boxed.K).max() <= 1e-12 * direct.K.abs().max()
    assert torch.equal(direct.transitions, boxed.transitions)


def test_linear_simulator_has_the_protocol():
    sim = LinearSimulator(random_plants(3, 2, 1, 1, 0.9, seed=0))
    assert isinstance(sim, Plant) and can_branch(sim)
    y0 = sim.reset()
    assert y0.shape == (3, 1)
    s = sim.save()
    y1 = sim.step(torch.ones(3, 1, dtype=torch.float64))
    sim.restore(s)
    assert torch.equal(sim.step(torch.ones(3, 1, dtype=torch.float64)), y1)


def test_adapter_refuses_wrong_shapes_and_parallel_rows():
    class Wrong:
        batch, ninputs, noutputs = 2, 1, 1

        def reset(self):
            return torch.zeros(2, 3)

        def step(self, u):
            return torch.full((2, 1), float("nan"))

    box = BlackBoxPlant(Wrong())
    with pytest.raises(PlantError, match=r"reset\(\) returned shape \(2, 3\); expected \(batch, p\) = \(2, 1\)"):
        box.reset()
    with pytest.raises(ValueError, match="one trajectory per episode"):
        box.step(torch.zeros(2, 5, 1, dtype=torch.float64))


def test_a_black_box_problem_has_no_ground_truth():
    problem = tm.TrackingProblem(BlackBoxPlant(LinearSimulator(random_plants(1, 2, 1, 1, 0.9, seed=0))),
                                 sinusoid_reference(1), 0.1, 0.001, 0.5, 2)
    with pytest.raises(PlantError, match="no model, hence no H\\*, K\\*; give validation"):
        problem.ground_truth()
