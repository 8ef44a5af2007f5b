"""Incremental checkpoints (run/checkpoint.py): the history is appended, never rewritten, and
resume stays exact, also from a folder whose history file holds a record its checkpoint does not
count (a crash between the two writes); an older checkpoint is refused by its format."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest
import torch

from torch_msql.run import checkpoint
from torch_msql.run import experiment
from torch_msql.run import train_command as train
from torch_msql.run.config import resolve_config

RAW = {
    "name": "incremental", "seed": 3,
    "plant": {"kind": "ups_inverter", "Ro": [45.0, 55.0]},
    "reference": {"kind": "sinusoid", "freq_hz": 50.0},
    "cost": {"Q": 0.1, "R": 0.001, "gamma": 0.5},
    "learner": {"samples": 30, "max_iterations": 6,
                "exploration": {"schedule": "window_start", "signal": "gaussian", "scale": 0.01}},
    "noise": {"measurement": [0.0, 1e-6], "process": 1e-7},
    "evaluation": {"steps": 100}, "logging": {"tensorboard": False},
}


def _strip(result: dict) -> dict:
    return {k: v for k, v in result.items() if k not in experiment.TIMING_FIELDS}


def _read(run_dir: Path) -> dict:
    return json.loads((run_dir / "result.json").read_text())


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("full") / "run"
    train.run_experiment(resolve_config(RAW), run_dir, echo=False)
    return run_dir


def _interrupted(run_dir: Path, j: int, on_saved=None):
    """Run until iteration j, record each checkpoint's size, then stop by SIGINT."""
    sizes = []

    def hook(learner, record):
        sizes.append((run_dir / checkpoint.CHECKPOINT).stat().st_size)
        if record["iteration"] == j:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(experiment.RunInterrupted):
        train.run_experiment(resolve_config(RAW), run_dir, echo=False, on_iteration=hook)
    return sizes


def test_history_is_appended_one_line_per_iteration(full):
    lines = (full / checkpoint.HISTORY).read_text().splitlines()
    result = _read(full)
    assert [json.loads(line) for line in lines] == result["history"]
    snap = torch.load(full / checkpoint.CHECKPOINT, weights_only=True)
    assert "history" not in snap and snap["history_len"] == len(lines) == result["iteration"]


def test_checkpoint_size_does_not_grow_with_the_history(tmp_path):
    sizes = _interrupted(tmp_path / "run", 5)
    assert max(sizes) - min(sizes) < 512          # the same tensors each time; no history inside


def test_resume_drops_a_record_its_checkpoint_does_not_count(tmp_path, full, capsys):
    run_dir = tmp_path / "run"
    _interrupted(run_dir, 3)
    with open(run_dir / checkpoint.HISTORY, "a") as fh:       # an iteration 4 whose checkpoint never landed
        fh.write(json.dumps({"iteration": 4, "stray": True}) + "\n{\"torn")
    assert train.main(["--resume", str(run_dir)]) == 0
    capsys.readouterr()
    assert _strip(_read(run_dir)) == _strip(_read(full))
    lines = (run_dir / checkpoint.HISTORY).read_text().splitlines()
    assert [json.loads(line) for line in lines] == _read(full)["history"]


def test_an_older_checkpoint_format_is_refused(tmp_path, capsys):
    """Format 1 held generator states the keyed draws cannot go on from: refused, folder kept."""
    run_dir = tmp_path / "run"
    _interrupted(run_dir, 2)
    path = run_dir / checkpoint.CHECKPOINT
    snap = torch.load(path, weights_only=True)
    history = [json.loads(line) for line in (run_dir / checkpoint.HISTORY).read_text().splitlines()]
    old = {k: v for k, v in snap.items() if k != "history_len"}
    old.update(format=1, history=json.dumps(history))
    torch.save(old, path)
    before = path.read_bytes()
    assert train.main(["--resume", str(run_dir)]) == 2
    assert f"is not a torch_msql checkpoint of format {checkpoint.FORMAT}" in capsys.readouterr().err
    assert path.read_bytes() == before


def test_a_history_shorter_than_the_checkpoint_is_refused(tmp_path, capsys):
    run_dir = tmp_path / "run"
    _interrupted(run_dir, 2)
    (run_dir / checkpoint.HISTORY).write_text("")
    assert train.main(["--resume", str(run_dir)]) == 2
    assert "holds 0 records but the checkpoint counts 2" in capsys.readouterr().err


def test_constant_tensors_are_saved_as_one_element_and_load_back_the_same(tmp_path):
    """A large tensor whose elements hold the same bits (zeros, NaN, -0.0) takes a few bytes in
    checkpoint.pt and loads back equal bit for bit, contiguous and writable; one that differs in
    a single element is saved whole."""
    zeros = torch.zeros(256, 28, 28, dtype=torch.float64)
    nan = torch.full((10000,), float("nan"), dtype=torch.float64)
    neg = torch.full((100, 100), -0.0, dtype=torch.float64)
    flags = torch.ones(70000, dtype=torch.bool)
    almost = torch.zeros(256, 28, 28, dtype=torch.float64)
    almost[17, 3, 5] = -0.0                       # equal to 0.0 as a number, not in its bits
    state = {"a": zeros, "b": [nan, (neg, flags)], "c": almost, "small": torch.arange(5.0),
             "H": torch.eye(3).expand(2, 3, 3), "K": torch.ones(2, 1, 2)}

    class Learner:
        iteration = 1

        def state_dict(self):
            return state

        def load_state_dict(self, sd):
            self.loaded = sd

    class Problem:
        noise = None

    config = {"name": "constant"}
    snap = checkpoint.snapshot(checkpoint.config_fingerprint(config), Learner(), Problem(), [], 0.0)
    assert snap["learner"]["a"].data_ptr() != zeros.data_ptr()          # a copy, not the learner's
    checkpoint.save_checkpoint(tmp_path, snap)
    size = (tmp_path / checkpoint.CHECKPOINT).stat().st_size
    assert size < almost.numel() * 8 + 20000       # only `almost` is written whole
    learner = Learner()
    checkpoint.restore(checkpoint.load_checkpoint(tmp_path, config), learner, Problem())
    loaded = learner.loaded
    assert loaded["H"].is_contiguous() and torch.equal(loaded["H"], state["H"])   # an expanded one: copied whole
    pairs = [(loaded["a"], zeros), (loaded["b"][0], nan), (loaded["b"][1][0], neg),
             (loaded["b"][1][1], flags), (loaded["c"], almost), (loaded["small"], state["small"])]
    for got, want in pairs:
        assert got.shape == want.shape and got.dtype == want.dtype and got.is_contiguous()
        bits = {8: torch.int64, 4: torch.int32, 1: torch.uint8}[want.element_size()]
        assert torch.equal(got.view(bits), want.view(bits))
    loaded["a"][0, 0, 0] = 1.0                     # its own memory, not a view of one element
    assert loaded["a"].sum() == 1.0


@pytest.mark.slow
def test_resume_from_compacted_checkpoints_equals_the_uninterrupted_run(tmp_path):
    """16 episodes of the inverter with noise: a run stopped after iteration 2 and resumed ends
    with the uninterrupted run's result.json and history. The monitor's undetermined directions
    are kept without zero columns: none here (they were 16 x 28 x 28 zeros)."""
    raw = {**RAW, "plant": {"kind": "ups_inverter", "Ro": [40.0 + i for i in range(16)]},
           "noise": {"measurement": 1e-6, "process": 1e-7}}
    full_dir, run_dir = tmp_path / "full", tmp_path / "run"
    train.run_experiment(resolve_config(raw), full_dir, echo=False)

    def stop(learner, record):
        if record["iteration"] == 2:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(experiment.RunInterrupted):
        train.run_experiment(resolve_config(raw), run_dir, echo=False, on_iteration=stop)
    saved = torch.load(run_dir / checkpoint.CHECKPOINT, weights_only=True)
    assert saved["learner"]["monitor"]["basis"].shape == (16, 28, 0)
    train.run_experiment(resolve_config(raw), run_dir, echo=False, resume=True)
    assert _strip(_read(run_dir)) == _strip(_read(full_dir))
    assert (run_dir / checkpoint.HISTORY).read_bytes() == (full_dir / checkpoint.HISTORY).read_bytes()
