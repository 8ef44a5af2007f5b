"""No run lost: interrupt, resume, and get the uninterrupted result bit for bit (CPU).

Also: the same config and seed give a bit-identical result.json (timing fields aside), and
--resume refuses what it must not load.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

from torch_msql.run import experiment
from torch_msql.run import train_command as train
from torch_msql.run.config import resolve_config

ROOT = Path(__file__).resolve().parents[2]

# gamma 0.5 takes ~8 iterations; Gaussian probing and noise make every generator matter.
RAW = {
    "name": "resume",
    "seed": 3,
    "plant": {"kind": "ups_inverter", "Ro": [45.0, 55.0]},
    "reference": {"kind": "sinusoid", "freq_hz": 50.0},
    "cost": {"Q": 0.1, "R": 0.001, "gamma": 0.5},
    "learner": {"samples": 30, "max_iterations": 9,
                "exploration": {"schedule": "window_start", "signal": "gaussian", "scale": 0.01}},
    "noise": {"measurement": [0.0, 1e-6], "process": 1e-7},
    "evaluation": {"steps": 100},
    "logging": {"tensorboard": False},
}


def _strip(result: dict) -> dict:
    return {k: v for k, v in result.items() if k not in experiment.TIMING_FIELDS}


def _read(run_dir: Path) -> dict:
    return json.loads((run_dir / "result.json").read_text())


def _interrupt_at(j: int, times: int = 1):
    def hook(learner, record):
        if record["iteration"] == j:
            for _ in range(times):
                os.kill(os.getpid(), signal.SIGINT)
    return hook


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("full") / "run"
    train.run_experiment(resolve_config(RAW), run_dir, echo=False)
    return _read(run_dir)


@pytest.mark.parametrize("j,times", [(1, 1), (4, 1), (4, 2)], ids=["after-1", "after-4", "twice-after-4"])
def test_interrupt_then_resume_equals_uninterrupted(tmp_path, capsys, uninterrupted, j, times):
    run_dir = tmp_path / "run"
    seen = {}
    handler_before = signal.getsignal(signal.SIGINT)     # SIG_IGN when the runner ignores SIGINT

    def hook(learner, record):
        seen[record["iteration"]] = (learner.H.clone(), learner.K.clone())
        _interrupt_at(j, times)(learner, record)

    with pytest.raises(experiment.RunInterrupted) as info:
        train.run_experiment(resolve_config(RAW), run_dir, echo=False, on_iteration=hook)
    assert info.value.iteration == j and info.value.signal_name == "SIGINT"
    stopped = _read(run_dir)
    assert stopped["run_state"] == "interrupted" and stopped["interrupted_by"] == "SIGINT"
    assert stopped["iteration"] == j and len(stopped["history"]) == j
    H, K = seen[j]
    assert torch.equal(torch.tensor(stopped["H"], dtype=torch.float64), H)
    assert torch.equal(torch.tensor(stopped["K"], dtype=torch.float64), K)
    assert stopped["history"] == uninterrupted["history"][:j]
    assert signal.getsignal(signal.SIGINT) is handler_before                  # handlers put back

    assert train.main(["--resume", str(run_dir)]) == 0
    capsys.readouterr()
    resumed = _read(run_dir)
    assert resumed["run_state"] == "completed"
    assert _strip(resumed) == _strip(uninterrupted)


def test_main_reports_interruption_with_exit_130(tmp_path, capsys, monkeypatch):
    """Through main(): exit 130 and one line that says how to resume."""
    real = train.run_experiment
    monkeypatch.setattr(train, "run_experiment",
                        lambda *a, **k: real(*a, **{**k, "on_iteration": _interrupt_at(2)}))
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(yaml.safe_dump(RAW))
    run_dir = tmp_path / "run"
    assert train.main(["--config", str(cfg), "--run-dir", str(run_dir)]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("interrupted by SIGINT after iteration 2;")
    assert f"--resume {run_dir}" in err[-1]


def _default_signals():
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)


@pytest.mark.slow
def test_sigterm_subprocess_leaves_interrupted_run(tmp_path):
    """The real process under SIGTERM: exit 143, result.json marked interrupted with the H and
    K of the checkpointed iteration, and a history bit-identical to this process's own run of
    the same config (reproducible across processes)."""
    raw = {**RAW, "learner": {**RAW["learner"], "max_iterations": 400, "tol": 1e-300}}
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(yaml.safe_dump(raw))
    run_dir = tmp_path / "run"
    # The child runs this tree's package (not whatever `pip install -e` the interpreter points
    # at: then parent and child ran different code) with the signals at their defaults (a
    # runner may ignore them); it is signalled only once it is inside its iterations.
    proc = subprocess.Popen([sys.executable, "-m", "torch_msql.train", "--config", str(cfg),
                             "--run-dir", str(run_dir)], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_default_signals,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        deadline, reached = time.time() + 300, False
        while not reached and time.time() < deadline and proc.poll() is None:
            ckpt = run_dir / "checkpoint.pt"
            reached = ckpt.exists() and torch.load(ckpt, weights_only=True)["iteration"] >= 2
            time.sleep(0.05)
        assert reached, f"the run did not reach iteration 2 (exit {proc.poll()})"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err
    assert "Traceback" not in err and "interrupted by SIGTERM" in err
    stopped = _read(run_dir)
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert stopped["run_state"] == "interrupted" and stopped["interrupted_by"] == "SIGTERM"
    assert stopped["iteration"] == ckpt["iteration"] >= 2
    assert torch.equal(torch.tensor(stopped["K"], dtype=torch.float64), ckpt["learner"]["K"])
    assert not list(run_dir.glob(".*.tmp"))                       # no half-written files
    j = stopped["iteration"]
    with pytest.raises(experiment.RunInterrupted):
        train.run_experiment(resolve_config(raw), tmp_path / "here", echo=False,
                             on_iteration=_interrupt_at(j))
    assert _read(tmp_path / "here")["history"] == stopped["history"]
    assert _read(tmp_path / "here")["K"] == stopped["K"]


@pytest.mark.slow
def test_internal_error_marks_failed_and_resume_completes(tmp_path, capsys, monkeypatch, uninterrupted):
    import torch_msql.learning.value_iteration as learner_module
    real_step = learner_module.MultistepQLearner.step

    def step(self):
        if self.iteration == 3:
            raise RuntimeError("simulated fault in iteration 4")
        return real_step(self)

    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(yaml.safe_dump(RAW))
    run_dir = tmp_path / "run"
    monkeypatch.setattr(learner_module.MultistepQLearner, "step", step)
    assert train.main(["--config", str(cfg), "--run-dir", str(run_dir)]) == 1
    failed = _read(run_dir)
    assert failed["run_state"] == "failed" and failed["iteration"] == 3
    assert "simulated fault" in failed["error"]
    monkeypatch.setattr(learner_module.MultistepQLearner, "step", real_step)
    assert train.main(["--resume", str(run_dir)]) == 0
    capsys.readouterr()
    assert _strip(_read(run_dir)) == _strip(uninterrupted)


@pytest.mark.slow
def test_same_seed_bit_identical_result(tmp_path, uninterrupted):
    """Reproducibility: the same config and seed, run again, give the same result.json."""
    train.run_experiment(resolve_config(RAW), tmp_path / "again", echo=False)
    again = _read(tmp_path / "again")
    assert _strip(again) == _strip(uninterrupted)
    other = resolve_config({**RAW, "seed": 4})
    train.run_experiment(other, tmp_path / "other", echo=False)
    assert _read(tmp_path / "other")["H"] != uninterrupted["H"]          # the seed does matter


def _completed_run(tmp_path) -> Path:
    raw = {**RAW, "learner": {**RAW["learner"], "max_iterations": 2}}
    run_dir = tmp_path / "done"
    train.run_experiment(resolve_config(raw), run_dir, echo=False)
    return run_dir


def _resume_error(run_dir, capsys) -> str:
    rc = train.main(["--resume", str(run_dir)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: --resume: "), err
    return err[0]


def test_resume_refuses_completed_run(tmp_path, capsys):
    run_dir = _completed_run(tmp_path)
    before = (run_dir / "result.json").read_bytes()
    assert "is complete" in _resume_error(run_dir, capsys)
    assert (run_dir / "result.json").read_bytes() == before


def test_resume_refuses_changed_config(tmp_path, capsys):
    run_dir = _completed_run(tmp_path)
    (run_dir / "result.json").unlink()
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    cfg["cost"]["gamma"] = 0.4
    (run_dir / "config.yaml").write_text(yaml.safe_dump(cfg))
    assert "was changed after the run started" in _resume_error(run_dir, capsys)


def test_resume_refuses_non_run_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert "holds no config.yaml" in _resume_error(tmp_path / "empty", capsys)
    assert "is not a folder" in _resume_error(tmp_path / "missing", capsys)


class _Payload:
    """A pickle that would run code when loaded without weights_only."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


@pytest.mark.parametrize("kind", ["pickle-code", "truncated"])
def test_resume_refuses_unsafe_or_broken_checkpoint(tmp_path, capsys, kind):
    run_dir = _completed_run(tmp_path)
    (run_dir / "result.json").unlink()
    marker = tmp_path / "pwned"
    if kind == "pickle-code":
        torch.save({"format": 1, "evil": _Payload(str(marker))}, run_dir / "checkpoint.pt")
    else:
        data = (run_dir / "checkpoint.pt").read_bytes()
        (run_dir / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    assert "cannot be read as a checkpoint" in _resume_error(run_dir, capsys)
    assert not marker.exists()


@pytest.mark.slow
def test_interrupt_inside_an_iteration_keeps_the_last_completed(tmp_path, capsys, monkeypatch, uninterrupted):
    """A KeyboardInterrupt in the middle of iteration 3 (after its data were collected): the run
    folder holds iteration 2, exactly, and resumes to the uninterrupted result."""
    import torch_msql.learning.value_iteration as learner_module
    real_solve = learner_module.MultistepQLearner.solve

    def solve(self, data, *args, **kwargs):
        if self.iteration == 2:
            self.H = self.H * 0.0 + float("nan")       # a half-done update must not survive
            raise KeyboardInterrupt
        return real_solve(self, data, *args, **kwargs)

    monkeypatch.setattr(learner_module.MultistepQLearner, "solve", solve)
    run_dir = tmp_path / "run"
    with pytest.raises(experiment.RunInterrupted) as info:
        train.run_experiment(resolve_config(RAW), run_dir, echo=False)
    assert info.value.iteration == 2
    stopped = _read(run_dir)
    assert stopped["run_state"] == "interrupted" and stopped["history"] == uninterrupted["history"][:2]
    assert all(v is not None for ep in stopped["H"] for row in ep for v in row)
    monkeypatch.setattr(learner_module.MultistepQLearner, "solve", real_solve)
    assert train.main(["--resume", str(run_dir)]) == 0
    capsys.readouterr()
    assert _strip(_read(run_dir)) == _strip(uninterrupted)


@pytest.mark.slow
def test_resume_keeps_the_safety_hold_state(tmp_path, capsys):
    """Measurement noise 1e-2 at gamma 0.9 makes value iteration hold updates (.safety): the held
    counts, streaks and the last safe kernel travel in the checkpoint, so a run interrupted after
    a hold and resumed ends exactly as the uninterrupted one (FORMAT 3, keyed draws)."""
    from torch_msql.run.config import apply_overrides, load_config
    config = apply_overrides(load_config(ROOT / "configs" / "paper_gamma09.yaml"), {
        "learner.samples": 200, "learner.beta": 0.0, "learner.max_iterations": 6,
        "learner.exploration.signal": "gaussian", "learner.exploration.scale": 0.05,
        "noise.measurement": [1e-2, 1e-2], "evaluation.steps": 100, "logging.tensorboard": False,
        "logging.progress": "never"})
    full = train.run_experiment(config, tmp_path / "full", echo=False)
    assert sum(d["held"] for d in full["status_detail"]) > 0, full["status_detail"]
    held_before = {}

    def hook(learner, record):
        held_before[record["iteration"]] = int(learner.safety.count.sum())
        _interrupt_at(3)(learner, record)

    with pytest.raises(experiment.RunInterrupted):
        train.run_experiment(config, tmp_path / "run", echo=False, on_iteration=hook)
    assert held_before[3] > 0                        # the checkpoint holds a nonzero safety state
    assert train.main(["--resume", str(tmp_path / "run")]) == 0
    capsys.readouterr()
    assert _strip(_read(tmp_path / "run")) == _strip(_read(tmp_path / "full"))
