"""The excess cost J(K)/J(K*) - 1 and the closed-loop stability in result.json (per episode and
per history line), the summary and TensorBoard; checked against independent computations."""

import math

import torch

from torch_msql.run.config import apply_overrides, load_config
from torch_msql.run.experiment import run_experiment
from torch_msql.run.summary import format_summary
from torch_msql.system.evaluation import closed_loop_radius, discounted_cost, excited_windows
from torch_msql.run.build import build_problem
from torch_msql.system.policy_cost import initial_moment


def _short_run(tmp_path, **overrides):
    """The paper's plant at gamma 0.9, stopped after 3 iterations (K still about 1e-2 off K*)."""
    config = apply_overrides(load_config("configs/paper_gamma09.yaml"), {
        "learner.max_iterations": 3, "evaluation.steps": 200, "logging.progress": "never", **overrides})
    return config, run_experiment(config, tmp_path / "run", echo=False)


def test_excess_cost_in_result_history_summary_and_tensorboard(tmp_path):
    config, result = _short_run(tmp_path)
    problem = build_problem(config)
    truth = problem.ground_truth()
    K = torch.tensor(result["K"], dtype=torch.float64)
    # independent of the advantage formula: J(K*) = E[X' P* X] from the Riccati solution, exactly;
    # the ratio of long rollouts over 256 windows drawn from the stated distribution, to sampling accuracy
    J_star = float((truth.P * initial_moment(problem)[:, :4, :4]).sum())
    assert math.isclose(result["policy_cost"]["cost_star"][0], J_star, rel_tol=1e-10)
    windows = excited_windows(problem, 256, seed=5)
    sampled = float(discounted_cost(problem, K, 330, windows) / discounted_cost(problem, truth.K, 330, windows)) - 1
    excess = result["excess_cost"][0]
    assert 1e-6 < excess < 1 and math.isclose(excess, sampled, rel_tol=0.2), (excess, sampled)
    assert math.isclose(result["policy_cost"]["cost"][0], J_star * (1 + excess), rel_tol=1e-12)
    assert result["closed_loop_stable"] == [bool(closed_loop_radius(problem, K)[0] < 1)] == [True]
    assert "initial_state" in result["policy_cost"]
    # every history line has both, and the excess falls as value iteration proceeds
    line = [h["excess_cost"][0] for h in result["history"]]
    assert len(line) == 3 and line[-1] == excess and line[0] > line[-1]
    assert all(h["closed_loop_stable"] == [True] for h in result["history"])
    text = format_summary({**result, "wall_time_s": 0.0}, tmp_path / "run")
    assert "excess cost J(K)/J(K*)-1" in text and f"{excess:.3e}" in text
    assert "closed loop stable        1/1" in text
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(tmp_path / "run"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"cost/excess_max", "cost/excess_median", "cost/stable_fraction", "eval/excess_cost_max"} <= tags
    logged = [e.value for e in acc.Scalars("cost/excess_max")]                  # float32 in the event file
    assert len(logged) == 3 and all(math.isclose(a, b, rel_tol=1e-6) for a, b in zip(logged, line))


def test_infinite_cost_is_null_in_json_and_inf_in_the_summary(tmp_path):
    _, result = _short_run(tmp_path)
    broken = {**result, "excess_cost": [None], "closed_loop_stable": [False], "wall_time_s": 0.0}
    text = format_summary(broken, tmp_path / "run")
    row = next(line for line in text.splitlines() if line.startswith("excess cost"))
    assert row.split()[-3:] == ["inf"] * 3
    assert "closed loop stable        0/1 episode(s)" in text and "discounted cost J(K) finite in 0/1" in text


def test_history_cost_recomputes_only_changed_gains_and_agrees_with_a_fresh_computation(tmp_path):
    """The history's cost fields (IterationCost: J(K*) once, only the episodes whose K moved)
    equal cost_fields computed afresh on the whole batch every iteration, while episodes of the
    sweep stop at different iterations."""
    from torch_msql.run.result import cost_fields
    config = apply_overrides(load_config("configs/ro_sweep.yaml"), {
        "cost.gamma": [0.009 + 0.04 * i for i in range(21)], "learner.max_iterations": 30,
        "evaluation.steps": 200, "logging.progress": "never",
        "logging.tensorboard": False})
    problem = build_problem(config)
    truth = problem.ground_truth()
    seen = []

    def check(learner, record):
        fresh = cost_fields(problem, learner.K, truth, full=False)
        assert record["closed_loop_stable"] == fresh["closed_loop_stable"]
        for a, b in zip(record["excess_cost"], fresh["excess_cost"]):
            assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-300), (a, b)
        seen.append(learner.active.sum().item())

    result = run_experiment(config, tmp_path / "run", echo=False, on_iteration=check)
    assert len(seen) == result["iteration"] >= 2
    assert len(set(result["iterations"])) > 1          # some episodes finished before others


def test_result_cost_fields_and_radius_reuse_the_last_record_and_agree_with_a_fresh_computation(tmp_path):
    """result.json's cost fields and closed-loop radius come from the history's last report
    (IterationCost, episodes recomputed only when their K moved): they equal cost_fields and
    closed_loop_radius computed afresh on the whole batch at the final K."""
    from torch_msql.run.result import cost_fields
    config = apply_overrides(load_config("configs/ro_sweep.yaml"), {
        "cost.gamma": [0.009 + 0.04 * i for i in range(21)], "learner.max_iterations": 30,
        "evaluation.steps": 200, "logging.progress": "never", "logging.tensorboard": False})
    result = run_experiment(config, tmp_path / "run", echo=False)
    assert len(set(result["iterations"])) > 1          # some episodes finished before others
    problem = build_problem(config)
    truth = problem.ground_truth()
    K = torch.tensor(result["K"], dtype=torch.float64)
    fresh = cost_fields(problem, K, truth, full=True)
    assert result["closed_loop_stable"] == fresh["closed_loop_stable"]
    assert result["policy_cost"]["finite"] == fresh["policy_cost"]["finite"]
    assert result["policy_cost"]["initial_state"] == fresh["policy_cost"]["initial_state"]
    pairs = [(result["excess_cost"], fresh["excess_cost"]),
             (result["policy_cost"]["cost"], fresh["policy_cost"]["cost"]),
             (result["policy_cost"]["cost_star"], fresh["policy_cost"]["cost_star"]),
             (result["closed_loop_radius"]["learned"], closed_loop_radius(problem, K).tolist()),
             (result["closed_loop_radius"]["optimal"], closed_loop_radius(problem, truth.K).tolist())]
    # the reused numbers come from batches of the episodes then active, the fresh ones from the
    # whole batch: the same doubling and eigvals, which may round differently in other blocks
    # (on this config they are equal to the last bit); 1e-9 leaves room for
    # that rounding and is far below what a change of K moves
    for got, want in pairs:
        assert len(got) == len(want) == 21
        for a, b in zip(got, want):
            assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-300), (a, b)
    assert result["history"][-1]["excess_cost"] == result["excess_cost"]
