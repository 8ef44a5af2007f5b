"""The hybrid learner (value iteration, then policy iteration once the data show the gain is
admissible) against the Riccati ground truth, and its admissibility test against the model."""

import json
import math

import pytest
import torch
from conftest import DT, random_plants, sinusoid_reference

import torch_msql as tm
from torch_msql.learning.policy_iteration import ADMISSIBLE_RTOL
from torch_msql.learning.hybrid import PI, VI, HybridLearner
from torch_msql.system.evaluation import closed_loop_radius


def _plant(A, B, C):
    return tm.LinearPlant(torch.tensor(A, dtype=DT), torch.tensor(B, dtype=DT), torch.tensor(C, dtype=DT))


def paper(gamma):
    ref = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4)
    return tm.TrackingProblem(tm.LinearPlant.ups_inverter(), ref, 0.1, 0.001, gamma, 2)


def unstable2(gamma):
    """Open-loop unstable (eigenvalues 1.1, 0.9), configs/unstable.yaml's plant."""
    plant = _plant([[1.1, 0.2], [0.0, 0.9]], [[0.0], [1.0]], [[1.0, 0.0]])
    return tm.TrackingProblem(plant, tm.Exosystem.sinusoid(5.0, 1.0, 0.0, 0.01), 1.0, 0.1, gamma, 2)


def unstable3(gamma):
    """Open-loop unstable third order (eigenvalues 1.1, 0.7, 0.4), configs/hybrid_unstable.yaml."""
    plant = _plant([[1.1, 0.3, 0.0], [0.0, 0.7, 0.3], [0.0, 0.0, 0.4]], [[0.0], [0.0], [1.0]],
                   [[1.0, 0.0, 0.0]])
    return tm.TrackingProblem(plant, tm.Exosystem.sinusoid(5.0, 1.0, 0.0, 0.01), 1.0, 0.1, gamma, 3)


def _probing(problem):
    """The paper's eq. 47 probing on its plant, Gaussian (0.5) elsewhere."""
    if problem.plant.nstates == 2 and bool((problem.R == 0.001).all()):
        return tm.Probing("paper", 0.001, problem.batch, 1, seed=0)
    return tm.Probing("gaussian", 0.5, problem.batch, problem.plant.ninputs, seed=0)


def _settings(problem, max_iterations=100):
    """30 rows on the paper's plant (as the paper), the unknowns + 10 elsewhere."""
    nf = problem.nz * (problem.nz + 1) // 2
    samples = 30 if _probing(problem).signal == "paper" else nf + 10
    return tm.LearnerSettings(beta=4.0, samples=samples, max_iterations=max_iterations)


def _relative(K, K_star):
    return (K - K_star).abs().flatten(1).amax(-1) / K_star.abs().flatten(1).amax(-1)


def _run(cls, problem, **kwargs):
    learner = cls(problem, _settings(problem), _probing(problem), **kwargs)
    while not learner.done:
        learner.step()
    return learner


def _vi_transitions_to(problem, K_star, rel):
    """Transitions multistep VI (beta 4) has used when its K is first within ``rel`` of K*."""
    vi = tm.MultistepQLearner(problem, _settings(problem), _probing(problem))
    while not vi.done:
        vi.step()
        if float(_relative(vi.K, K_star).max()) <= rel:
            return int(vi.transitions.max())
    return int(vi.transitions.max())          # never: all it used


@pytest.mark.parametrize("make, gamma", [(paper, 0.9), (paper, 0.99), (unstable2, 0.95),
                                         (unstable2, 0.99), (unstable3, 0.95), (unstable3, 0.99)])
def test_from_zero_gain_within_15_iterations_and_fewer_transitions_than_vi(make, gamma):
    problem = make(gamma)
    truth = problem.ground_truth()
    hybrid = _run(HybridLearner, problem)
    assert hybrid.status() == ["ok"]
    assert float(_relative(hybrid.K, truth.K)) <= 1e-6
    assert int(hybrid.iterations) <= 15
    assert int(hybrid.transitions) < _vi_transitions_to(problem, truth.K, 1e-6)


@pytest.mark.parametrize("make", [unstable2, unstable3])
def test_open_loop_unstable_start_is_value_iteration_first(make):
    """K0 = 0 does not stabilize the discounted loop (sqrt(0.99) 1.1 = 1.094); its evaluated
    kernel is clearly indefinite (measured: margin about -100 and -10) and the learner holds
    the switch back until a value-iteration gain is admissible (measured: K^2)."""
    problem = make(0.99)
    learner = HybridLearner(problem, _settings(problem), _probing(problem))
    radius, phase, margin = [], [], []
    while not learner.done:
        radius.append(float(closed_loop_radius(problem, learner.K) * problem.gamma.sqrt()))
        info = learner.step()
        phase.append(int(info.phase)), margin.append(float(info.margin))
    assert radius[0] > 1.09 and phase[0] == VI and margin[0] < -1.0
    first = phase.index(PI)
    assert first >= 1 and all(r >= 1 for r in radius[:first]) and radius[first] < 1
    assert all(p == PI for p in phase[first:])
    assert int(learner.rule.switched_at) == first + 1 and int(learner.rule.fallbacks) == 0


def test_each_episode_switches_on_its_own_and_never_on_a_destabilizing_gain():
    """16 random open-loop unstable third-order plants, batched. In several of them the first
    value-iteration gains are themselves destabilizing (measured, episode 3: sqrt(gamma) times
    the closed-loop radius 1.121, 1.121, 1.114, 1.109, 1.071, then 0.937, where it switches);
    every accepted gain is admissible by the model, and every episode reaches K*."""
    plants = random_plants(16, 3, 1, 1, 1.15, seed=2)
    problem = tm.TrackingProblem(plants, sinusoid_reference(1), 1.0, 1.0, 0.95, 3)
    truth = problem.ground_truth()
    learner = HybridLearner(problem, _settings(problem, max_iterations=25), _probing(problem))
    radius, accepted = [], []
    while not learner.done:
        radius.append(closed_loop_radius(problem, learner.K) * problem.gamma.sqrt())
        info = learner.step()
        accepted.append(info.active.cpu() & info.admissible)
    radius, accepted = torch.stack(radius, 1), torch.stack(accepted, 1)        # (batch, iterations)
    assert bool((radius[accepted] < 1).all())
    held_back = (radius >= 1) & ~accepted
    nonzero_gains_held = held_back[:, 2:].sum(-1)          # K^0 = K^1 = 0: the later ones count
    assert int(nonzero_gains_held.max()) >= 3
    assert len(set(learner.rule.switched_at.tolist())) >= 3                 # each on its own
    assert bool((learner.rule.switched_at > 0).all())
    assert float(_relative(learner.K, truth.K).max()) <= 1e-6


def test_the_test_accepts_exactly_the_gains_the_model_calls_admissible():
    """One iteration from 48 gains around K* (some stabilizing, some not): the data-side test
    never accepts a gain with sqrt(gamma) closed-loop radius >= 1, and accepts those clearly
    inside (radius < 0.98); it rejects those clearly outside (radius > 1.02)."""
    one = unstable2(0.95).plant
    plants = tm.LinearPlant(one.A.expand(48, 2, 2), one.B.expand(48, 2, 1), one.C.expand(48, 1, 2))
    problem = tm.TrackingProblem(plants, tm.Exosystem.sinusoid(5.0, 1.0, 0.0, 0.01), 1.0, 0.1, 0.95, 2)
    truth = problem.ground_truth()
    g = torch.Generator().manual_seed(4)
    spread = torch.linspace(0.0, 1.5, 48, dtype=DT).reshape(-1, 1, 1)
    K0 = truth.K * (1 + spread * torch.randn(truth.K.shape, generator=g, dtype=DT))
    radius = closed_loop_radius(problem, K0) * problem.gamma.sqrt()
    learner = HybridLearner(problem, _settings(problem), _probing(problem), K0=K0)
    info = learner.step()
    ok = info.admissible & ~learner.failed.cpu()
    assert bool((radius[ok] < 1).all())
    assert bool(ok[radius < 0.98].all()) and bool((~ok[radius > 1.02]).all())
    assert int((radius < 0.98).sum()) >= 5 and int((radius > 1.02).sum()) >= 5          # not vacuous
    outside = radius > 1.02        # rejected because the kernel is indefinite, or the data diverged
    assert bool(((info.margin < -ADMISSIBLE_RTOL) | learner.failed.cpu())[outside].all())


def test_accepted_step_is_policy_evaluation_and_a_failed_one_value_iteration():
    """Same data, same solve: where the test passes, the new kernel is policy iteration's (the
    paper's plant, K0 = 0 stable); where a policy-iteration-phase episode fails it (K0 = 0 on an
    unstable plant), it is value iteration's, counted as a fallback."""
    problem = paper(0.9)
    hybrid = HybridLearner(problem, _settings(problem), _probing(problem))
    pi = tm.PolicyIterationLearner(problem, _settings(problem), _probing(problem))
    hybrid.step(), pi.step()
    torch.testing.assert_close(hybrid.H, pi.H, rtol=0, atol=0)
    assert hybrid.rule.phase.tolist() == [PI]

    problem = unstable2(0.99)
    hybrid = HybridLearner(problem, _settings(problem), _probing(problem))
    hybrid.rule.phase[:] = PI
    vi = tm.MultistepQLearner(problem, _settings(problem), _probing(problem))
    hybrid.step(), vi.step()
    torch.testing.assert_close(hybrid.H, vi.H, rtol=0, atol=0)
    assert hybrid.rule.phase.tolist() == [VI] and hybrid.rule.fallbacks.tolist() == [1]


def test_state_dict_round_trip_continues_identically():
    problem = unstable3(0.95)
    straight = HybridLearner(problem, _settings(problem, max_iterations=6), _probing(problem))
    for _ in range(6):
        straight.step()
    first = HybridLearner(problem, _settings(problem, max_iterations=6), _probing(problem))
    for _ in range(3):
        first.step()
    resumed = HybridLearner(problem, _settings(problem, max_iterations=6), _probing(problem))
    resumed.load_state_dict(first.state_dict())
    for _ in range(3):
        resumed.step()
    torch.testing.assert_close(resumed.H, straight.H, rtol=0, atol=0)
    assert resumed.rule.switched_at.tolist() == straight.rule.switched_at.tolist()
    assert resumed.rule.phase.tolist() == straight.rule.phase.tolist()


def test_config_run_records_the_phase(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from torch_msql.run.config import load_config
    from torch_msql.run.experiment import run_experiment
    from torch_msql.run.summary import format_summary
    result = run_experiment(load_config("configs/hybrid_unstable.yaml"), tmp_path / "run", echo=False)
    assert result["status"] == ["ok"] and result["method"] == "hybrid"
    phases = [h["phase"][0] for h in result["history"]]
    assert phases[0] == "value_iteration" and phases[-1] == "policy_iteration"
    assert result["status_detail"][0]["switched_at"] == phases.index("policy_iteration") + 1
    assert json.loads((tmp_path / "run" / "result.json").read_text())["history"][0]["admissible"] == [False]
    assert "switch to PI at iteration" in format_summary(result, tmp_path / "run")
    events = EventAccumulator(str(tmp_path / "run"))
    events.Reload()
    values = [e.value for e in events.Scalars("schedule/phase")]
    assert values == [1.0 if p == "policy_iteration" else 0.0 for p in phases]
    assert math.isfinite(result["K_error"][0]) and result["K_error"][0] < 1e-6


def test_relearn_starts_the_masked_episodes_over_in_value_iteration():
    """After a plant change (online mode's relearn), the masked episode's phase, switch point and
    fallbacks are reset, so its first horizon is value iteration's again; the other keeps its
    own. Truth: the learner's contract (relearn resets iteration and convergence)."""
    problem = tm.TrackingProblem(random_plants(2, 3, 1, 1, 1.1, seed=7), sinusoid_reference(1), 1.0, 0.1, 0.9, 3)
    learner = _run(HybridLearner, problem)
    assert (learner.rule.switched_at > 0).all() and (learner.rule.phase == PI).all()
    before = (learner.rule.phase.clone(), learner.rule.switched_at.clone())
    learner.relearn(torch.tensor([True, False]))
    rule = learner.rule
    assert int(rule.phase[0]) == VI and int(rule.switched_at[0]) == 0 and int(rule.fallbacks[0]) == 0
    assert int(learner.rule.phase[1]) == int(before[0][1]) and int(learner.rule.switched_at[1]) == int(before[1][1])
    assert learner.iteration == 0 and not bool(learner.converged[0]) and bool(learner.converged[1])
    assert learner.horizon() == tm.step_size(learner.settings.beta, 0)
