"""Runs that fail: a NaN from the plant ends as the documented non_finite status (not a crash),
a plant refused while running (exit 2) leaves no run folder and loses nothing under runs/, and
exporting a failed run's gain warns."""

from __future__ import annotations

import json

import pytest
import yaml

from torch_msql.run import train_command as train
from torch_msql.run import export
from torch_msql.run.config import resolve_config

from faulty_plants import A, B, C


def _config(plant: dict, **learner) -> dict:
    return {"name": "faulty", "plant": plant, "reference": {"kind": "sinusoid", "freq_hz": 5.0, "T": 0.01},
            "cost": {"Q": 1.0, "R": 0.1, "gamma": 0.8},
            "learner": {"samples": 30, "window": 1, "max_iterations": 3, **learner},
            "validation": {"kind": "state_space", "A": [[A]], "B": [[B]], "C": [[C]]},
            "evaluation": {"steps": 50}, "logging": {"tensorboard": True}}


def _nan(batch: int) -> dict:
    return {"kind": "python", "target": "faulty_plants:nan_plant", "kwargs": {"batch": batch, "at": 40}}


def test_nan_from_the_plant_is_non_finite_not_a_crash(tmp_path):
    """One episode, every_step: the NaN reaches the least squares (cond 0), which the TensorBoard
    log took to math.log10 and crashed on."""
    cfg = resolve_config(_config(_nan(1), beta=0.0, exploration={"schedule": "every_step"}))
    result = train.run_experiment(cfg, tmp_path / "run", echo=False)
    assert result["run_state"] == "completed" and result["status"] == ["non_finite"]
    assert json.loads((tmp_path / "run" / "result.json").read_text())["status"] == ["non_finite"]


def test_nan_under_the_guard_is_non_finite_and_blames_the_plant_not_K_star(tmp_path, capsys):
    """Two episodes on one trajectory each (bursts, guarded): episode 0's NaN is non_finite (it
    was reported as |y| reaching inf), and K*, whose closed loop is stable, is not blamed."""
    result = train.run_experiment(resolve_config(_config(_nan(2), exploration={"schedule": "bursts"})),
                                  tmp_path / "run", echo=True)
    summary = capsys.readouterr().out
    assert result["status"][0] == "non_finite" and result["status"][1] != "non_finite"
    assert result["closed_loop_radius"]["optimal"][0] < 1
    message = result["status_detail"][0]["message"]
    assert message.startswith("NaN or Inf in the measured output y")
    assert "reached inf" not in summary and "does not stabilize this plant" not in summary
    assert "though K* stabilizes the model" in message


def test_export_of_a_failed_run_warns_naming_its_status(tmp_path, capsys):
    cfg = resolve_config(_config(_nan(1), beta=0.0, exploration={"schedule": "every_step"}))
    train.run_experiment(cfg, tmp_path / "run", echo=False)
    assert export.main(["--run-dir", str(tmp_path / "run"), "--out", str(tmp_path / "K.npz")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warning: episode 0's status is non_finite"), err
    assert (tmp_path / "K.npz").is_file()


def test_env_that_ends_its_episode_exits_2_leaving_no_run_folder(tmp_path, monkeypatch, capsys):
    pytest.importorskip("gymnasium")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs" / "earlier").mkdir(parents=True)
    (tmp_path / "runs" / "earlier" / "result.json").write_text("{}")
    plant = {"kind": "gymnasium", "env": "faulty_plants:ending_env", "kwargs": {"steps": 50}}
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(_config(plant, exploration={"schedule": "bursts"})))
    rc = train.main(["--config", "cfg.yaml"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "ended its episode" in err[0], err
    assert [p.name for p in (tmp_path / "runs").iterdir()] == ["earlier"]
    assert (tmp_path / "runs" / "earlier" / "result.json").read_text() == "{}"
