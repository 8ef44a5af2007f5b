"""The learner contract (IterativeLearner): what it demands, its defaults, and relearn(mask)."""

import inspect

import pytest
import torch

import torch_msql as tm
from conftest import learn, max_abs
from torch_msql.learning.base import IterativeLearner
from torch_msql.run.build import LEARNERS


def test_the_contract_names_what_every_learner_must_implement():
    assert IterativeLearner.__abstractmethods__ == {"step", "status_flags", "state_dict", "load_state_dict"}

    class Partial(IterativeLearner):
        def step(self):
            return None

    with pytest.raises(TypeError, match="abstract"):
        Partial()


def test_every_registered_learner_keeps_the_contract():
    from torch_msql.baselines.critic import CriticLearner

    classes = [tm.MultistepQLearner, tm.BPTTLearner, CriticLearner]
    for cls in classes:
        assert issubclass(cls, IterativeLearner) and not inspect.isabstract(cls), cls
    assert {"value_iteration", "policy_iteration", "identify", "critic", "bptt"} <= set(LEARNERS)


def test_defaults_for_what_a_learner_need_not_say():
    class Fixed(IterativeLearner):
        def __init__(self):
            self.converged = torch.tensor([True, False])
            self.failed = torch.tensor([False, False])

        def step(self):
            raise AssertionError

        def status_flags(self):
            return {"not_converged": ~self.converged}

        def state_dict(self):
            return {}

        def load_state_dict(self, sd):
            pass

    learner = Fixed()
    assert learner.status_details() == [{"status": "ok", "message": ""},
                                        {"status": "not_converged", "message": ""}]
    assert learner.result_extras() == {}
    assert learner.monitor is None and learner.evaluations is None
    assert learner.attach_run_dir("/nonexistent/run") is None      # writes nothing


def test_relearn_restarts_only_the_masked_episodes():
    """Two copies of the paper's episode learn to H*; relearning episode 0 restarts its iterations
    (N_j from 1 again), it converges to H* again, and episode 1 is left exactly as it was."""
    problem = tm.TrackingProblem(tm.LinearPlant.ups_inverter(Ro=[50.0, 50.0]),
                                 tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4), 0.1, 1e-3, 0.009, 2)
    truth = problem.ground_truth()
    learner = learn(problem, samples=30, signal="paper", scale=0.001, max_iterations=50)
    assert learner.converged.all()
    H1, K1, iterations = learner.H[1].clone(), learner.K[1].clone(), learner.iterations.clone()

    learner.relearn(torch.tensor([True, False]))
    assert learner.active.tolist() == [True, False] and not learner.done
    assert learner.iteration == 0 and learner.horizon() == 1
    info = learner.step()
    assert info.N_j == 1 and info.active.tolist() == [True, False]
    while not learner.done:
        learner.step()
    assert learner.converged.all()
    assert learner.iterations[0] > iterations[0] and learner.iterations[1] == iterations[1]
    assert torch.equal(learner.H[1], H1) and torch.equal(learner.K[1], K1)
    assert max_abs(learner.H, truth.H).max() < 1e-8          # as test_paper_experiment_reaches_the_optimum


def test_advance_runs_the_behaviour_trajectory_under_the_given_gain(paper_problem):
    """x[k+1] = A x[k] + B u[k] with u[k] = -K zp[k], from the plant matrices directly."""
    truth = paper_problem.ground_truth()
    learner = learn(paper_problem, samples=30, signal="paper", scale=0.001, max_iterations=50)
    plant = paper_problem.plant
    for _ in range(3):
        k, x = learner.k, learner.state.x.clone()
        zp = paper_problem.zp(learner.state)
        state, u, nxt, U = learner.advance(truth.K)
        u_expected = -torch.einsum("bij,bj->bi", truth.K, zp)
        torch.testing.assert_close(u, u_expected, rtol=0, atol=0)
        x_next = torch.einsum("bij,bj->bi", plant.A, x) + torch.einsum("bij,bj->bi", plant.B, u_expected)
        torch.testing.assert_close(nxt.x, x_next, rtol=1e-12, atol=1e-15)
        assert learner.k == k + 1 and learner.state is nxt and torch.equal(state.x, x)
        assert U.shape == (1,) and bool((U >= 0).all())


def test_a_rule_of_ones_own_runs_in_the_driver(paper_problem):
    """The driver runs any UpdateRule: value iteration's rule with a one-step horizon of its own
    is one-step value iteration (beta 0), bit for bit, and its name is the learner's."""
    from torch_msql.learning.rules import ValueIteration

    class OneStep(ValueIteration):
        name = "one_step"

        def horizon(self, learner):
            return 1

    settings = tm.LearnerSettings(beta=4.0, samples=30, max_iterations=8)
    own = tm.MultistepQLearner(paper_problem, settings, tm.Probing("paper", 1e-3, 1, 1, seed=0), rule=OneStep())
    plain = tm.MultistepQLearner(paper_problem, tm.LearnerSettings(beta=0.0, samples=30, max_iterations=8),
                                 tm.Probing("paper", 1e-3, 1, 1, seed=0))
    while not own.done:
        assert own.step().N_j == 1
    while not plain.done:
        plain.step()
    assert own.name == "one_step" and own.iteration == plain.iteration
    assert torch.equal(own.H, plain.H) and torch.equal(own.K, plain.K) and own.status() == plain.status()
