"""The kernel's reference block (the value of the reference alone): value iteration moves it by
its own recursion only, so the stopping rule leaves it out and closes it at its fixed point.

Truths: the recursion ``Hww' = A + gamma^N F^N' Hww F^N`` checked on the learner's own step (a
perturbed block against the prediction), and H* of the Riccati solution (scipy's DARE)."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch

from torch_msql.learning.value_iteration import MultistepQLearner
from torch_msql.run.build import build_learner, build_problem
from torch_msql.run.config import load_config
from torch_msql.studies import physical_plants

ROOT = Path(__file__).resolve().parents[2]


def _config(name: str) -> dict:
    """A physical plant (a set point, q = 1) or a shipped config (the paper's sinusoid, q = 2)."""
    if name in physical_plants.names():
        return physical_plants.config(name)
    config = load_config(ROOT / "configs" / f"{name}.yaml")
    config["logging"]["tensorboard"] = False
    return config


def _block(problem) -> slice:
    start = (problem.plant.ninputs + problem.plant.noutputs) * problem.window
    return slice(start, start + problem.exo.nstates)


@pytest.mark.parametrize("name", ["buck_converter", "paper_gamma09"])
def test_a_changed_reference_block_moves_no_gain_and_maps_by_its_own_recursion(name):
    """Two copies of a learner 4 iterations in, one with its reference block changed by delta,
    take the same next step (same rows): K equal to what the least squares resolve (the change
    of the targets enters through a solve of condition cond: a relative error eps cond), and
    the block's difference is gamma^N F^N' delta F^N (the rest of H unchanged, to the same)."""
    config = _config(name)
    problem = build_problem(config)
    learner = build_learner(config, problem)
    for _ in range(4):
        learner.step()
    w = _block(problem)
    a, b = copy.deepcopy(learner), copy.deepcopy(learner)
    q = problem.exo.nstates
    delta = 1e-3 * float(learner.H.abs().max()) * (torch.eye(q, dtype=learner.H.dtype) + 0.5)
    b.H[:, w, w] += delta
    N_j = a.rule.horizon(a)
    info, _ = a.step(), b.step()
    resolved = torch.finfo(torch.float64).eps * float(info.cond.max())
    assert float((a.K - b.K).abs().max() / a.K.abs().max()) <= resolved
    G = torch.linalg.matrix_power(problem.exo.F[0], N_j)
    predicted = float(problem.gamma[0]) ** N_j * G.T @ delta @ G
    diff = (b.H - a.H)[0]
    scale = float(b.H.abs().max())
    assert float((diff[w, w] - predicted).abs().max()) <= resolved * scale
    diff[w, w] = 0.0
    assert float(diff.abs().max()) <= resolved * scale


@pytest.mark.parametrize("name", ["buck_converter", "paper_gamma09"])
def test_the_stop_leaves_the_block_out_and_closes_it_at_h_star(name, monkeypatch):
    """Default settings: ok with K and H within 1e-8 of K*, H* (measured: buck 1.4e-14 and
    4.3e-11 in 8 iterations, where waiting on the block took 69; paper at gamma 0.9: 4.5e-11 and
    1.5e-11 in 9, against 19). Without the closure the same stop leaves the block off H* by more
    than 1e-6 (its recursion had not settled): the closure is what puts it there."""
    def run():
        config = _config(name)
        problem = build_problem(config)
        learner = build_learner(config, problem)
        while not learner.done:
            learner.step()
        truth = problem.ground_truth()
        rel = lambda X, Y: float((X - Y).abs().max() / Y.abs().max())    # noqa: E731
        return learner, rel(learner.K, truth.K), rel(learner.H, truth.H)

    learner, K_err, H_err = run()
    assert [s.value for s in learner.status()] == ["ok"], learner.status_details()[0]["message"]
    assert K_err < 1e-8 and H_err < 1e-8, (K_err, H_err)
    iterations = learner.iteration
    monkeypatch.setattr(MultistepQLearner, "closed_reference_block", lambda self, H_old, H_new, N_j, block: H_new)
    learner, K_open, H_open = run()
    assert learner.iteration == iterations and K_open == K_err
    assert H_open > 1e-6, H_open


def test_kept_rows_are_not_closed_by_one_steps_recursion():
    """With learner.reuse the sweeps take each collection to the kept rows' fixed point, block and
    all, so the block's recursion is not one step and the closure does not apply: H stays within
    1e-8 of H* (measured 9.5e-11; reading the recursion off the sweeps put it 3.2e-5 off)."""
    config = physical_plants.config("buck_converter", {"learner.beta": 0.0, "learner.reuse": "all"})
    problem = build_problem(config)
    learner = build_learner(config, problem)
    while not learner.done:
        learner.step()
    truth = problem.ground_truth()
    assert [s.value for s in learner.status()] == ["ok"]
    assert float((learner.H - truth.H).abs().max() / truth.H.abs().max()) < 1e-8
