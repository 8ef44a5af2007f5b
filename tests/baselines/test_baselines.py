"""The baselines (policy iteration, identify-then-design, one-step and multistep VI) against the
Riccati ground truth, and policy iteration's refusal of a destabilizing start."""

import pytest
import torch

import torch_msql as tm
from conftest import DT, max_abs, random_plants, sinusoid_reference
from torch_msql.run.build import build_learner, build_problem
from torch_msql.run.config import resolve_config
from torch_msql.errors import PlantError
from torch_msql.baselines.identify import IdentifyLearner, certainty_equivalent_kernel
from torch_msql.learning.policy_iteration import PolicyIterationLearner, closed_loop_radius
from torch_msql.system.reconstruction import reconstruction_matrices

UNSTABLE = {"kind": "state_space", "A": [[1.05, 0.1], [0.0, 0.7]], "B": [[0.0], [1.0]], "C": [[1.0, 0.0]]}


def _problem(batch=4, gamma=0.5, radius=0.9, seed=3):
    plants = random_plants(batch, 2, 1, 1, radius, seed=seed)
    return tm.TrackingProblem(plants, sinusoid_reference(1), 1.0, 0.3, gamma, 2)


def _learn(cls, problem, beta=4.0, max_iterations=80, K0=None, schedule="window_start", reuse="auto"):
    settings = tm.LearnerSettings(beta=beta, samples=38, max_iterations=max_iterations, schedule=schedule,
                                  reuse=reuse)
    learner = cls(problem, settings, tm.Probing("gaussian", 0.5, problem.batch, 1, seed=0), K0=K0)
    while not learner.done:
        learner.step()
    return learner


@pytest.mark.parametrize("cls, beta", [
    (tm.MultistepQLearner, 0.0),          # one-step value iteration
    (tm.MultistepQLearner, 1.0),
    (tm.MultistepQLearner, 4.0),
    (PolicyIterationLearner, 0.0),
    (IdentifyLearner, 0.0),
])
def test_each_method_converges_to_h_star(cls, beta):
    problem = _problem()
    truth = problem.ground_truth()
    learner = _learn(cls, problem, beta=beta)
    assert learner.converged.all(), learner.status()
    assert learner.status() == ["ok"] * problem.batch
    assert max_abs(learner.H, truth.H).max() < 1e-8
    assert max_abs(learner.K, truth.K).max() < 1e-7


def test_identify_needs_two_iterations_and_policy_iteration_few():
    """Exact data: the ARX model is exact at once (the second iteration confirms it); policy
    iteration converges (quadratically) where one-step VI, at gamma 0.9, has not yet."""
    problem = _problem(gamma=0.9)
    ident = _learn(IdentifyLearner, problem)
    assert ident.iterations.tolist() == [2] * problem.batch
    pi = _learn(PolicyIterationLearner, problem)
    assert pi.converged.all()
    vi = _learn(tm.MultistepQLearner, problem, beta=0.0, max_iterations=int(pi.iterations.max()) + 2,
                reuse="none")                      # one solve per collection (no kept rows)
    assert not vi.converged.any()


def test_identify_rank_deficient_message_states_the_arx_rank_and_survives_a_checkpoint():
    """Where the ARX regression lost rank, the status is rank_deficient and the message gives
    that rank against the N(m+p) regressors (not H's directions); the flag is in the state."""
    problem = _problem(batch=1, gamma=0.5)
    learner = IdentifyLearner(problem, tm.LearnerSettings(samples=38, max_iterations=1),
                              tm.Probing("gaussian", 0.5, 1, 1, seed=0))
    learner.step()
    learner.rule.arx_full = torch.tensor([False])          # as if the inputs had not excited it
    learner.converged[:] = False
    detail = learner.status_details()[0]
    assert learner.status() == ["rank_deficient"] and detail["status"] == "rank_deficient"
    assert "ARX regression" in detail["message"] and "of its 4 regressors" in detail["message"], detail["message"]
    restored = IdentifyLearner(problem, tm.LearnerSettings(samples=38, max_iterations=1),
                               tm.Probing("gaussian", 0.5, 1, 1, seed=0))
    restored.load_state_dict(learner.state_dict())
    assert restored.rule.arx_full.tolist() == [False]


def test_identified_arx_is_the_window_map_of_lemma_1():
    """The ARX coefficients equal C [Mu, My] restricted to x (Lemma 1), computed from the model."""
    problem = _problem(gamma=0.5)
    learner = _learn(IdentifyLearner, problem)
    p = problem.plant
    Mu, My, _ = reconstruction_matrices(p.A, p.B, p.C, problem.exo.F, 2)
    n = p.nstates
    exact = p.C @ torch.cat([Mu[:, :n], My[:, :n]], -1)
    torch.testing.assert_close(learner.rule.Theta, exact, rtol=0, atol=1e-10)
    H, ok = certainty_equivalent_kernel(problem, exact)
    assert ok.all()
    assert max_abs(H, problem.ground_truth().H).max() < 1e-10


def test_closed_loop_radius_agrees_with_the_state_feedback_closed_form():
    """For K = K_X M (the optimal gain) and zero reference, u = -K_X[:, :n] x: the loop's radius is
    that of A - B K_X[:, :n] (the window adds only nilpotent shift registers)."""
    problem = _problem(batch=5, gamma=0.7, radius=1.1, seed=5)
    truth = problem.ground_truth()
    n = problem.plant.nstates
    Acl = problem.plant.A - problem.plant.B @ truth.K_X[:, :, :n]
    expected = torch.linalg.eigvals(Acl).abs().amax(-1)
    torch.testing.assert_close(closed_loop_radius(problem, truth.K), expected, rtol=1e-9, atol=1e-12)
    zero = torch.zeros_like(truth.K)
    torch.testing.assert_close(closed_loop_radius(problem, zero),
                               torch.linalg.eigvals(problem.plant.A).abs().amax(-1), rtol=1e-9, atol=1e-12)


def _config(**learner):
    return resolve_config({"plant": UNSTABLE, "reference": {"kind": "sinusoid", "T": 1e-3},
                           "cost": {"Q": 1.0, "R": 0.1, "gamma": 0.5},
                           "learner": {"exploration": {"signal": "gaussian", "scale": 0.1}, **learner},
                           "logging": {"tensorboard": False}})


def test_policy_iteration_refuses_an_unstable_start():
    config = _config(method="policy_iteration")
    problem = build_problem(config)
    with pytest.raises(PlantError, match=r"learner\.initial_gain: policy_iteration needs a stabilizing "
                                         r"initial gain.*radius of 1\.0500"):
        build_learner(config, problem)
    build_learner(_config(method="value_iteration"), problem)     # VI needs no stabilizing start


def test_policy_iteration_refusal_is_exit_status_2(tmp_path, capsys):
    from torch_msql.run.train_command import main
    import yaml
    path = tmp_path / "pi.yaml"
    path.write_text(yaml.safe_dump(_config(method="policy_iteration")))
    assert main(["--config", str(path), "--run-dir", str(tmp_path / "run")]) == 2
    assert "learner.initial_gain" in capsys.readouterr().err
    assert not (tmp_path / "run").exists() or not any((tmp_path / "run").iterdir())


def test_policy_iteration_from_a_stabilizing_gain_on_an_unstable_plant():
    config = _config(method="policy_iteration")
    problem = build_problem(config)
    # A stabilizing start from a model-based design of the same plant at another discount.
    other = build_problem(_config(method="policy_iteration") | {"cost": {"Q": 1.0, "R": 1.0, "gamma": 0.99}})
    K0 = other.ground_truth().K
    assert float(closed_loop_radius(problem, K0)) < 1
    learner = build_learner(resolve_config({**config, "learner": {**config["learner"],
                                                                  "initial_gain": K0[0].tolist()}}), problem)
    while not learner.done:
        learner.step()
    assert learner.converged.all()
    assert max_abs(learner.H, problem.ground_truth().H).max() < 1e-8


def test_policy_iteration_flags_an_inadmissible_policy_from_the_data():
    """Bypassing the model check: evaluating K = 0 where sqrt(gamma) A is unstable gives an
    indefinite kernel; the learner evaluates it again on fresh data (noise can fail one test),
    then freezes that episode as not_admissible."""
    A = torch.tensor([[1.2, 0.1], [0.0, 0.5]], dtype=DT)
    plant = tm.LinearPlant(A, torch.tensor([[0.0], [1.0]], dtype=DT), torch.tensor([[1.0, 0.0]], dtype=DT))
    problem = tm.TrackingProblem(plant, sinusoid_reference(1), 1.0, 0.1, 0.99, 2)
    learner = PolicyIterationLearner(problem, tm.LearnerSettings(samples=38, max_iterations=20),
                                     tm.Probing("gaussian", 0.5, 1, 1, seed=0))
    while not learner.done:
        learner.step()
    assert learner.status() == ["not_admissible"]
    assert learner.iteration == 7                     # MAX_BACKTRACKS + 1 evaluations
    assert (learner.K == 0).all()                     # frozen at the gain before it


def test_dispatch_by_method_name():
    config = resolve_config({"plant": {"kind": "ups_inverter"}, "learner": {"method": "identify"},
                             "logging": {"tensorboard": False}})
    problem = build_problem(config)
    assert build_learner(config, problem).name == "identify"
    config["learner"]["method"] = "policy_iteration"
    assert build_learner(config, problem).name == "policy_iteration"
