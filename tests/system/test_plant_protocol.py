"""The plant protocol: LinearPlant behind the reset/step adapter learns what LinearPlant learns."""

import numpy as np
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


def test_the_window_and_the_cost_record_the_input_the_plant_applied():
    """A plant that saturates and says so (step returns (y, u_applied)): the window's ubar, the
    behaviour's u and U = e'Qe + u'Ru all hold the clipped input, and y is the linear plant's
    response to it."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from hidden_plants import HiddenBatch, matrices
    from torch_msql.learning.rollouts import run_behaviour
    problem = tm.TrackingProblem(BlackBoxPlant(HiddenBatch(seeds=(3,), u_max=0.5)), sinusoid_reference(1),
                                 0.1, 0.001, 0.5, 2)
    commands = [2.0, -0.25, -3.0]
    state = problem.initial_state()
    for k, c in enumerate(commands):
        u = torch.tensor([[c]], dtype=torch.float64)
        e = problem.plant.output(state.x) - problem.exo.reference(state.w)
        state, U, _ = problem.step(state, u)
        applied = max(-0.5, min(0.5, c))
        assert float(state.window.ubar[0, 0, 0]) == applied
        assert torch.allclose(U, 0.1 * e[:, 0] ** 2 + 0.001 * applied ** 2, rtol=1e-15, atol=0)
    A, B, C = matrices(3)
    x = np.zeros(2)
    for c in commands:
        x = A @ x + B[:, 0] * max(-0.5, min(0.5, c))
    y = float((C @ x)[0])
    assert abs(float(problem.plant.output(state.x)[0, 0]) - y) <= 1e-12 * abs(y)
    K = torch.full((1, 1, problem.nzp), 10.0, dtype=torch.float64)       # commands far past the limit
    traj, _, _ = run_behaviour(problem, state, 0, K, lambda k: torch.zeros(1, 1, dtype=torch.float64), 5)
    assert traj.u.abs().max() <= 0.5 and (traj.u.abs() == 0.5).any()


def test_an_applied_input_of_the_wrong_shape_is_refused():
    class Wrong:
        batch, ninputs, noutputs = 1, 1, 1

        def reset(self):
            return torch.zeros(1, 1)

        def step(self, u):
            return torch.zeros(1, 1), torch.zeros(1, 2)

    with pytest.raises(PlantError, match=r"step\(\) returned an applied input of shape \(1, 2\); expected "
                                         r"\(batch, m\) = \(1, 1\)"):
        BlackBoxPlant(Wrong()).step(torch.zeros(1, 1, dtype=torch.float64))


def test_gymnasium_clips_to_each_envs_action_space_and_reports_it():
    """Envs of one plant with different bounds: each action is clipped to its own env's Box
    before the env sees it, and the clipped action is the applied input."""
    gym = pytest.importorskip("gymnasium")
    from torch_msql.system.gym_plant import GymPlant

    class Box1(gym.Env):
        def __init__(self, bound):
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)
            self.action_space = gym.spaces.Box(-bound, bound, (1,), np.float64)
            self.seen = None

        def reset(self, *, seed=None, options=None):
            return np.zeros(1), {}

        def step(self, action):
            self.seen = np.array(action, dtype=np.float64)
            return 2 * self.seen, 0.0, False, False, {}

    envs = [Box1(np.inf), Box1(3.0), Box1(1.0)]
    plant = BlackBoxPlant(GymPlant(envs))
    plant.reset()
    y, applied = plant.step_applied(torch.full((3, 1), -5.0, dtype=torch.float64))
    assert applied[:, 0].tolist() == [-5.0, -3.0, -1.0] == [float(e.seen[0]) for e in envs]
    assert y[:, 0].tolist() == [-10.0, -6.0, -2.0]
