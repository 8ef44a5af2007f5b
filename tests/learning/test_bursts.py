"""The bursts schedule (one physical trajectory) and its guard."""

import pytest
import torch

import torch_msql as tm
from conftest import max_abs
from torch_msql.run.build import build_learner, build_problem
from torch_msql.run.config import resolve_config
from torch_msql.errors import ConfigError
from torch_msql.learning.guard import output_bound
from torch_msql.learning.policy_iteration import closed_loop_radius
from torch_msql.learning.rollouts import collect
from torch_msql.system.trace import Trace


def _paper(gamma):
    plant = tm.LinearPlant.ups_inverter(Ro=[50.0] * (len(gamma) if isinstance(gamma, list) else 1))
    return tm.TrackingProblem(plant, tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4), 0.1, 1e-3, gamma, 2)


def test_bursts_rows_are_exact_at_the_fixed_point(paper_problem):
    """With H^j = H*, K^j = K* the multistep target of bursts rows is exactly z'H*z: no bias."""
    truth = paper_problem.ground_truth()
    learner = tm.MultistepQLearner(paper_problem, tm.LearnerSettings(samples=40),
                                   tm.Probing("gaussian", 0.05, 1, 1, seed=0), H0=truth.H, K0=truth.K)
    data, _, k = collect("bursts", paper_problem, learner.state, learner.k, truth.K, learner.probing,
                         40, 6, lead=4)
    assert data.steps == 40 * (4 + 6) and k == learner.k + data.steps
    H, res = learner.solve(data)
    assert (res.rank == 28).all()
    assert max_abs(H, truth.H).max() < 1e-10


@pytest.mark.parametrize("lead", [2, 4])
def test_bursts_converge_on_the_paper_experiment(lead):
    problem = _paper(0.009)
    truth = problem.ground_truth()
    learner = tm.MultistepQLearner(
        problem, tm.LearnerSettings(samples=30, schedule="bursts", lead=lead, max_iterations=12),
        tm.Probing("gaussian", 0.009, 1, 1, seed=0), guard_bound=output_bound(problem, None, 10.0))
    with Trace(problem) as trace:
        while not learner.done:
            learner.step()
    assert learner.status() == ["ok"]
    assert max_abs(learner.H, truth.H).max() < 1e-9
    assert not learner.guard.tripped.any()
    # one trajectory, never reset: every step of it was recorded and none jumped back to x0
    assert len(trace) == int(learner.transitions[0]) - problem.window
    assert problem.step_hooks == []                       # the guard is gone after each step


@pytest.mark.slow
def test_guard_trips_where_an_intermediate_policy_destabilizes():
    """Beta 4, lead N on one trajectory, five episodes (gamma 0.5 to 0.99): once the policy tracks
    well the bursts data lose rank and some iterates destabilize the plant. Judged afterwards with
    the model (closed-loop radius): the guard trips in those episodes and only there, every gain
    it caught running is destabilizing, its fallback is stabilizing and brings the plant back;
    without the guard the same episodes leave the bound far behind."""
    gammas = [0.5, 0.9, 0.99, 0.9, 0.99]
    problem = _paper(gammas)
    # The old fixed rank cut-off (1e-10) cuts weakly excited directions of the bursts data, and
    # the iterates that result destabilize the plant: the case the guard exists for. (At the
    # default cut-off from precision these episodes learn K without tripping it.)
    settings = tm.LearnerSettings(samples=30, schedule="bursts", max_iterations=8, rank_rtol=1e-10)
    bound = output_bound(problem, None, 10.0)
    assert bound.tolist() == pytest.approx([10.0] * 5)           # 10 x the 1 V amplitude

    learner = tm.MultistepQLearner(problem, settings, tm.Probing("gaussian", 0.05, 5, 1, seed=0),
                                            guard_bound=bound)
    ran = []                                       # (gain, active) of every iteration
    with Trace(problem) as trace:
        while not learner.done:
            ran.append((learner.K.clone(), learner.active.clone()))
            learner.step()
        for _ in range(300):                       # the fallback gains run on
            learner.state, _, _ = problem.step(learner.state, problem.policy(learner.K, learner.state))
    tripped = learner.guard.tripped
    assert tripped.any()
    unstable_ran = torch.stack([(closed_loop_radius(problem, K) > 1) & a for K, a in ran]).any(0)
    assert torch.equal(tripped, unstable_ran)
    caught = torch.nan_to_num(learner.guard.K_tripped)
    assert (closed_loop_radius(problem, caught)[tripped] > 1).all()
    assert (closed_loop_radius(problem, learner.guard.K_safe) < 1).all()
    assert torch.equal(learner.K[tripped], learner.guard.K_safe[tripped])
    assert [s == "guard_tripped" for s in learner.status()] == tripped.tolist()
    y = trace.arrays()["y"].abs()
    assert (learner.guard.peak[tripped] > 10.0).all() and float(y.max()) < 100.0
    assert float(y[:, -50:].max()) < 2.0           # back near the reference under K_safe
    extras = learner.result_extras()["guard"]
    assert extras["tripped"] == tripped.tolist()
    assert all((j > 0) == t for j, t in zip(extras["tripped_at_iteration"], extras["tripped"]))

    unguarded = tm.MultistepQLearner(problem, settings, tm.Probing("gaussian", 0.05, 5, 1, seed=0))
    with Trace(problem) as trace:
        while not unguarded.done:
            unguarded.step()
    peak = trace.arrays()["y"].abs().nan_to_num(float("inf")).flatten(1).amax(-1)
    assert (peak[tripped] > 1e3).all()


def test_guard_report_in_result_json(tmp_path):
    from torch_msql.run.experiment import run_experiment
    config = resolve_config({
        "seed": 6,                  # the keyed draws of seeds 6, 8 and 11 (of 0..11) trip it
        "plant": {"kind": "ups_inverter"}, "cost": {"gamma": [0.009, 0.9]},
        "learner": {"max_iterations": 8, "rank_rtol": 1e-10,      # a tripping case, as above
                    "exploration": {"schedule": "bursts", "signal": "gaussian", "scale": 0.05}},
        "evaluation": {"steps": 100}, "logging": {"tensorboard": False, "progress": "never"}})
    result = run_experiment(config, tmp_path / "run", echo=False)
    guard = result["guard"]
    assert guard["tripped"] == [False, True]
    assert result["status"][1] == "guard_tripped"
    assert guard["bound"] == [10.0, 10.0]
    assert guard["K_tripped"][0][0][0] is None and guard["K_tripped"][1][0][0] is not None
    import json
    assert json.loads((tmp_path / "run" / "result.json").read_text())["guard"] == guard


@pytest.mark.parametrize("learner, message", [
    ({"exploration": {"schedule": "bursts", "lead": 0}}, "learner.exploration.lead"),
    ({"guard": {"max_output": -1.0}}, "learner.guard.max_output"),
    ({"guard": {"factor": 0.0}}, "learner.guard.factor"),
    ({"exploration": {"schedule": "burst"}}, "did you mean 'bursts'"),
])
def test_bursts_config_errors(learner, message):
    with pytest.raises(ConfigError, match=message.replace(".", r"\.")):
        resolve_config({"plant": {"kind": "ups_inverter"}, "learner": learner})


def test_guard_needs_a_bound_when_the_reference_is_zero():
    config = resolve_config({"plant": {"kind": "ups_inverter"}, "reference": {"amplitude": 0.0},
                             "learner": {"exploration": {"schedule": "bursts"}}})
    with pytest.raises(ConfigError, match=r"learner\.guard\.max_output"):
        build_learner(config, build_problem(config))
    config["learner"]["guard"]["max_output"] = 5.0
    assert float(build_learner(config, build_problem(config)).guard.bound) == 5.0
