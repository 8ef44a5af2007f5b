"""Gradient descent through the simulator (method bptt) against the Riccati ground truth."""

import json
import math

import pytest
import torch
import yaml

import torch_msql as tm
from conftest import max_abs, random_plants, sinusoid_reference
from torch_msql.baselines.bptt import BPTTLearner, BPTTSettings
from torch_msql.run.config import apply_overrides, resolve_config
from torch_msql.system.evaluation import cost_ratio, excited_windows
from torch_msql.run.experiment import run_experiment


def _run(learner):
    while not learner.done:
        learner.step()
    return learner


@pytest.mark.slow
@pytest.mark.parametrize("optimizer, steps", [("lbfgs", 50), ("adam", 600)])
def test_bptt_gain_converges_to_k_star(paper_problem, optimizer, steps):
    truth = tm.ground_truth(*(getattr(paper_problem.plant, k) for k in "ABC"), paper_problem.exo.F,
                            paper_problem.exo.Cr, paper_problem.Q, paper_problem.R, paper_problem.gamma, 2)
    learner = _run(BPTTLearner(paper_problem, BPTTSettings(optimizer=optimizer, max_iterations=steps)))
    assert learner.status() == ["ok"]
    assert max_abs(learner.K, truth.K).item() < 1e-4
    assert torch.isnan(learner.H).all()                   # no Q-kernel: written as null


@pytest.mark.slow
def test_bptt_batch_of_random_plants_converges_per_episode():
    plants = random_plants(3, 2, 1, 1, 0.9, seed=5)
    problem = tm.TrackingProblem(plants, sinusoid_reference(1), 1.0, 0.3, 0.5, 2)
    truth = problem.ground_truth()
    learner = _run(BPTTLearner(problem, BPTTSettings(max_iterations=60)))
    assert learner.status() == ["ok"] * 3
    assert max_abs(learner.K, truth.K).max().item() < 1e-4
    # K* is optimal from every window: the learned gain's cost cannot be below it
    windows = excited_windows(problem, 32, seed=11)
    ratio = cost_ratio(problem, learner.K, truth.K, windows, 60)
    assert (ratio > 1 - 1e-9).all() and (ratio < 1 + 1e-6).all()


def test_bptt_counts_its_plant_steps(paper_problem):
    s = BPTTSettings(max_iterations=3, windows=16)
    learner = _run(BPTTLearner(paper_problem, s))
    expected = s.windows * paper_problem.window + learner.evaluations * s.windows * learner.horizon
    assert learner.transitions.tolist() == [expected]
    assert learner.evaluations >= learner.iteration


def test_bptt_resumes_from_its_state_dict(paper_problem):
    straight = BPTTLearner(paper_problem, BPTTSettings(optimizer="adam", max_iterations=6))
    for _ in range(6):
        straight.step()
    first = BPTTLearner(paper_problem, BPTTSettings(optimizer="adam", max_iterations=6))
    for _ in range(3):
        first.step()
    sd = first.state_dict()
    resumed = BPTTLearner(paper_problem, BPTTSettings(optimizer="adam", max_iterations=6))
    resumed.load_state_dict(sd)
    for _ in range(3):
        resumed.step()
    assert torch.equal(resumed.K, straight.K)
    assert resumed.transitions.tolist() == straight.transitions.tolist()


@pytest.mark.slow
def test_bptt_cli_run_writes_null_kernel(tmp_path):
    raw = yaml.safe_load(open("configs/bptt.yaml"))
    raw["learner"]["max_iterations"] = 20
    config = resolve_config(raw)
    result = run_experiment(config, tmp_path / "run", echo=False)
    saved = json.loads((tmp_path / "run" / "result.json").read_text())
    assert saved["method"] == "bptt" and saved["H_error"] == [None]
    assert saved["K_error"][0] < 1e-4
    assert saved["bptt"]["evaluations"] == result["bptt"]["evaluations"] > 0


@pytest.mark.slow
def test_bptt_tensorboard_log_has_no_nan_scalar(tmp_path):
    """BPTT has no Q-kernel: its log leaves out H error and dH (NaN by construction) and logs
    its rollout horizon under its own tag, not as the step count N_j."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    config = apply_overrides(yaml.safe_load(open("configs/bptt.yaml")),
                             {"learner.max_iterations": 3, "learner.bptt.windows": 8})
    run_experiment(config, tmp_path / "run", echo=False)
    acc = EventAccumulator(str(tmp_path / "run"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"error/K_max", "data/rank_min", "schedule/bptt_horizon"} <= tags
    assert not {"schedule/N_j", "error/H_max", "convergence/dH_max"} & tags
    nan = [(tag, e.step) for tag in tags for e in acc.Scalars(tag) if not math.isfinite(e.value)]
    assert nan == []
