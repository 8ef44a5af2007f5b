"""Messages that misled a new user, each now saying what it means: the reference size of a
sinusoid, the closed-loop line, the wall time's scope, and the K error in TensorBoard and the
summary (absolute and relative, under the same names)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from torch_msql.errors import ConfigError
from torch_msql.run import train_command as train
from torch_msql.run.build import build_problem
from torch_msql.run.config import resolve_config
from torch_msql.run.summary import format_summary

UPS = {"name": "msg", "plant": {"kind": "ups_inverter", "Ro": [45.0, 55.0]},
       "reference": {"kind": "sinusoid", "freq_hz": 50.0},
       "cost": {"Q": 0.1, "R": 0.001, "gamma": 0.009},
       "learner": {"samples": 30, "max_iterations": 3,
                   "exploration": {"schedule": "window_start", "signal": "paper", "scale": 0.001}},
       "evaluation": {"steps": 50}, "logging": {"tensorboard": True}}


def test_a_sinusoid_for_two_outputs_names_the_reference_not_its_hidden_Cr():
    cfg = resolve_config({"name": "p2", "plant": {"kind": "python", "target": "faulty_plants:two_outputs"},
                          "reference": {"kind": "sinusoid", "freq_hz": 5.0, "T": 0.01},
                          "learner": {"window": 1, "exploration": {"schedule": "bursts"}}})
    with pytest.raises(ConfigError) as exc:
        build_problem(cfg)
    text = str(exc.value)
    assert text.startswith("reference: a sinusoid is one reference signal, but the python plant has p = 2 "
                           "outputs (its step() output)") and "reference.Cr" not in text


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """Two episodes, three iterations; the summary as train prints it."""
    run_dir = tmp_path_factory.mktemp("msg") / "run"
    result = train.run_experiment(resolve_config(UPS), run_dir, echo=False)
    return run_dir, result, format_summary(result, run_dir)


def test_the_closed_loop_line_says_what_is_finite(short_run):
    _, result, summary = short_run
    finite = sum(v is not None for v in result["excess_cost"])
    assert "excess cost infinite in" not in summary
    assert f"discounted cost J(K) finite in {finite}/2 (sqrt(gamma) radius < 1)" in summary


def test_the_wall_time_says_what_it_covers(short_run):
    _, result, summary = short_run
    line = next(t for t in summary.splitlines() if t.startswith("wall time"))
    assert line == (f"wall time  {result['wall_time_s']:.2f} s of learning and evaluation (not counted: "
                    "starting Python and torch, building the problem and K*)")


def test_K_error_is_the_same_figure_in_tensorboard_and_the_summary(short_run):
    """error/K_max is max|K - K*| as the summary's max|K - K*| row; error/K_rel_max is
    max|K - K*| / max|K*| as its relative row, both from result.json's K and K*."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    run_dir, result, summary = short_run
    K, K_star = np.array(result["K"]), np.array(result["K_star"])
    absolute = np.abs(K - K_star).reshape(2, -1).max(-1)
    relative = absolute / np.abs(K_star).reshape(2, -1).max(-1)
    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    logged = {tag: acc.Scalars(tag)[-1].value for tag in ("error/K_max", "error/K_rel_max")}   # float32
    assert math.isclose(logged["error/K_max"], absolute.max(), rel_tol=1e-6)
    assert math.isclose(logged["error/K_rel_max"], relative.max(), rel_tol=1e-6)
    row = next(t for t in summary.splitlines() if t.startswith("max|K - K*| / max|K*|")).split()[-3:]
    assert math.isclose(float(row[-1]), relative.max(), rel_tol=1e-3)        # printed to 4 digits
    assert math.isclose(float(row[0]), relative.min(), rel_tol=1e-3)
