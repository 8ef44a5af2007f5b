"""Operations a new user tries: signals at every stage of a run, unusable folders, a removed
checkpoint. Each ends with one line on stderr and the documented exit status, and leaves every
file already under the run folder as it was."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from torch_msql.run import experiment
from torch_msql.run import train_command as train
from torch_msql.run import rundir
from torch_msql.run.checkpoint import GracefulStop
from torch_msql.run.config import resolve_config

ROOT = Path(__file__).resolve().parents[2]

RAW = {
    "name": "ops",
    "seed": 3,
    "plant": {"kind": "ups_inverter", "Ro": [45.0, 55.0]},
    "reference": {"kind": "sinusoid", "freq_hz": 50.0},
    "cost": {"Q": 0.1, "R": 0.001, "gamma": 0.5},
    "learner": {"samples": 30, "max_iterations": 4,
                "exploration": {"schedule": "window_start", "signal": "gaussian", "scale": 0.01}},
    "evaluation": {"steps": 100},
    "logging": {"tensorboard": False},
}


def _cfg(tmp_path, raw=RAW) -> Path:
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def _files(folder: Path) -> dict:
    """Every file under ``folder`` with its bytes and modification time."""
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.iterdir())}


def _main(argv, capsys) -> tuple[int, list[str]]:
    rc = train.main(argv)
    return rc, capsys.readouterr().err.strip().splitlines()


def _one_error(rc, err, fragment):
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: ") and fragment in err[0], (rc, err)


# -- signals ------------------------------------------------------------------------------------
def test_interrupt_while_wrapping_up_names_the_resumable_run(tmp_path, capsys, monkeypatch):
    """A Ctrl-C after the last iteration (during the evaluation): config.yaml and checkpoint.pt
    exist, so the message must not say "nothing was written"; exit 130, and resume completes."""
    real = experiment.result_fields

    def result(*args, **kwargs):
        if args[5] == "completed":
            raise KeyboardInterrupt
        return real(*args, **kwargs)
    monkeypatch.setattr(experiment, "result_fields", result)
    run_dir = tmp_path / "run"
    rc, err = _main(["--config", str(_cfg(tmp_path)), "--run-dir", str(run_dir)], capsys)
    assert rc == 130 and len(err) == 1, err
    assert "nothing was written" not in err[0]
    assert err[0].startswith("interrupted by SIGINT after iteration 4;") and "resume" in err[0]
    assert {"config.yaml", "checkpoint.pt"} <= set(os.listdir(run_dir))
    monkeypatch.setattr(experiment, "result_fields", real)
    assert train.main(["--resume", str(run_dir)]) == 0
    assert json.loads((run_dir / "result.json").read_text())["run_state"] == "completed"


def test_interrupt_before_the_run_folder_exists_writes_nothing(tmp_path, capsys, monkeypatch):
    def slow_truth(problem):
        raise KeyboardInterrupt
    monkeypatch.setattr(experiment, "build_ground_truth", slow_truth)
    monkeypatch.chdir(tmp_path)
    rc, err = _main(["--config", str(_cfg(tmp_path))], capsys)
    assert rc == 130 and err == ["interrupted by SIGINT before the run started; nothing was written"]
    assert sorted(os.listdir(tmp_path)) == ["cfg.yaml"]


def test_second_signal_while_opening_the_run_folder_removes_it(tmp_path, capsys, monkeypatch):
    """Two signals between config.yaml and the first checkpoint: no half-made run is left."""
    real = experiment.save_checkpoint

    def save(run_dir, snap):
        if snap["iteration"] == 0:
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)
        return real(run_dir, snap)
    monkeypatch.setattr(experiment, "save_checkpoint", save)
    run_dir = tmp_path / "run"
    rc, err = _main(["--config", str(_cfg(tmp_path)), "--run-dir", str(run_dir)], capsys)
    assert rc == 130 and err[-1] == "interrupted by SIGINT before the run started; nothing was written"
    assert not run_dir.exists()


def test_second_signal_inside_a_library_that_swallows_keyboardinterrupt(tmp_path, capsys, monkeypatch):
    """Lightning's Trainer turns a KeyboardInterrupt into sys.exit(1) (lightning/pytorch/trainer/
    call.py); the second signal in a long iteration must still end as an interrupted run, exit
    130, with the last completed iteration kept."""
    import torch_msql.learning.value_iteration as vi
    real_solve = vi.MultistepQLearner.solve

    def solve(self, data, *args, **kwargs):
        if self.iteration == 2:
            try:                      # what Lightning does around a fit
                os.kill(os.getpid(), signal.SIGINT)
                os.kill(os.getpid(), signal.SIGINT)
            except KeyboardInterrupt:
                sys.exit(1)
        return real_solve(self, data, *args, **kwargs)
    monkeypatch.setattr(vi.MultistepQLearner, "solve", solve)
    run_dir = tmp_path / "run"
    rc, err = _main(["--config", str(_cfg(tmp_path)), "--run-dir", str(run_dir)], capsys)
    assert rc == 130 and err[-1].startswith("interrupted by SIGINT after iteration 2;"), err
    stopped = json.loads((run_dir / "result.json").read_text())
    assert stopped["run_state"] == "interrupted" and stopped["iteration"] == 2
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["iteration"] == 2


def test_graceful_stop_puts_back_whatever_handler_was_there():
    """Also when the runner ignores SIGINT (nohup, a background job): GracefulStop restores it."""
    before = signal.getsignal(signal.SIGINT)
    try:
        for handler in (signal.SIG_IGN, signal.default_int_handler):
            signal.signal(signal.SIGINT, handler)
            with GracefulStop(echo=False):
                assert signal.getsignal(signal.SIGINT) is not handler
            assert signal.getsignal(signal.SIGINT) is handler
    finally:
        signal.signal(signal.SIGINT, before)


def _default_sigint():
    signal.signal(signal.SIGINT, signal.SIG_DFL)     # the suite may run with SIGINT ignored


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_signal_while_torch_loads_is_one_line(tmp_path, sig):
    """The real command, signalled while it imports torch (found by -X importtime's lines):
    one line, exit 130/143, no traceback, nothing written."""
    run_dir = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-X", "importtime", "-m", "torch_msql.train", "--config",
                             str(_cfg(tmp_path)), "--run-dir", str(run_dir)], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, preexec_fn=_default_sigint)
    try:
        seen = []
        for line in proc.stderr:
            seen.append(line)
            if line.rstrip().endswith("torch_msql._startup"):    # the guard is in place
                proc.send_signal(getattr(signal, sig))
                break
        err = [line for line in proc.stderr.read().splitlines() if not line.startswith("import time:")]
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == {"SIGINT": 130, "SIGTERM": 143}[sig], (seen[-3:], err)
    assert err == [f"interrupted by {sig} while starting; nothing was written"]
    assert not run_dir.exists()


# -- folders ------------------------------------------------------------------------------------
def test_run_dir_below_a_file(tmp_path, capsys):
    (tmp_path / "afile").write_text("mine")
    rc, err = _main(["--config", str(_cfg(tmp_path)), "--run-dir", str(tmp_path / "afile" / "run")], capsys)
    _one_error(rc, err, "a file is in the way")
    assert (tmp_path / "afile").read_text() == "mine"


def test_runs_root_is_a_file(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs").write_text("mine")
    rc, err = _main(["--config", str(_cfg(tmp_path))], capsys)
    _one_error(rc, err, "run folder root: cannot create 'runs'")
    assert (tmp_path / "runs").read_text() == "mine"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_run_dir(tmp_path, capsys):
    run_dir = tmp_path / "ro"
    run_dir.mkdir()
    run_dir.chmod(0o500)
    try:
        rc, err = _main(["--config", str(_cfg(tmp_path)), "--run-dir", str(run_dir)], capsys)
    finally:
        run_dir.chmod(0o700)
    _one_error(rc, err, "is not writable")
    assert list(run_dir.iterdir()) == []


@pytest.mark.parametrize("existing", [True, False], ids=["empty-folder", "new-folder"])
def test_unwritable_run_dir_as_the_file_system_reports_it(tmp_path, capsys, monkeypatch, existing):
    """The write test as a read-only mount answers it (also for root): PermissionError."""
    real = rundir.tempfile.mkstemp

    def mkstemp(*args, **kwargs):
        if str(kwargs.get("prefix", "")).startswith(".write-test"):
            raise PermissionError(13, "Permission denied")
        return real(*args, **kwargs)
    monkeypatch.setattr(rundir.tempfile, "mkstemp", mkstemp)
    run_dir = tmp_path / "ro"
    if existing:
        run_dir.mkdir()
    rc, err = _main(["--config", str(_cfg(tmp_path)), "--run-dir", str(run_dir)], capsys)
    _one_error(rc, err, "is not writable (Permission denied)")
    assert run_dir.exists() == existing and (not existing or list(run_dir.iterdir()) == [])


def test_config_names_a_folder(tmp_path, capsys):
    rc, err = _main(["--config", str(tmp_path)], capsys)
    _one_error(rc, err, "is a folder")


@pytest.mark.parametrize("text", ["", "# only a comment\n"], ids=["empty", "comment"])
def test_empty_config_file(tmp_path, capsys, text):
    (tmp_path / "cfg.yaml").write_text(text)
    rc, err = _main(["--config", str(tmp_path / "cfg.yaml")], capsys)
    _one_error(rc, err, "the file is empty")
    assert "plant.A" not in err[0]


def test_config_not_utf8(tmp_path, capsys):
    (tmp_path / "cfg.yaml").write_bytes(b"name: \xff\xfe\n")
    rc, err = _main(["--config", str(tmp_path / "cfg.yaml")], capsys)
    _one_error(rc, err, "not a text file in UTF-8")


def test_huge_samples_refused_before_any_allocation(tmp_path, capsys, monkeypatch):
    """1e9 rows: refused with the size it would need (the paper's l = 7: 28 features)."""
    monkeypatch.chdir(tmp_path)
    raw = {**RAW, "learner": {**RAW["learner"], "samples": 10 ** 9}}
    rc, err = _main(["--config", str(_cfg(tmp_path, raw))], capsys)
    # 32 (the documented factor) x 1e9 x 28 x 2 x 8 bytes = 1.43e13 bytes
    _one_error(rc, err, "learner.samples: 1000000000 rows x 28 features x 2 episodes x 8 bytes would need "
               "about 14.3 TB")
    assert "above the limit of 8.59 GB" in err[0]
    assert sorted(os.listdir(tmp_path)) == ["cfg.yaml"]


# -- resume ---------------------------------------------------------------------------------------
def _interrupted_run(tmp_path) -> Path:
    run_dir = tmp_path / "run"

    def hook(learner, record):
        if record["iteration"] == 2:
            os.kill(os.getpid(), signal.SIGINT)
    with pytest.raises(experiment.RunInterrupted):
        train.run_experiment(resolve_config(RAW), run_dir, echo=False, on_iteration=hook)
    return run_dir


def test_resume_without_checkpoint_is_refused(tmp_path, capsys):
    """Once it restarted from iteration 0 with exit 0; now exit 2 and the folder untouched."""
    run_dir = _interrupted_run(tmp_path)
    (run_dir / "checkpoint.pt").unlink()
    before = _files(run_dir)
    rc, err = _main(["--resume", str(run_dir)], capsys)
    _one_error(rc, err, "holds no checkpoint.pt")
    assert _files(run_dir) == before


def test_resume_refuses_other_options(tmp_path, capsys):
    run_dir = _interrupted_run(tmp_path)
    before = _files(run_dir)
    rc, err = _main(["--resume", str(run_dir), "--set", "learner.beta=0"], capsys)
    _one_error(rc, err, "--set cannot be used with --resume")
    assert _files(run_dir) == before


def test_set_overrides_a_key_on_the_command_line(tmp_path, capsys):
    run_dir = tmp_path / "run"
    rc, _ = _main(["--config", str(_cfg(tmp_path)), "--out", str(run_dir),
                   "--set", "learner.max_iterations=2", "--set", "cost.gamma=0.4"], capsys)
    assert rc == 0
    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert saved["learner"]["max_iterations"] == 2 and saved["cost"]["gamma"] == 0.4
    assert json.loads((run_dir / "result.json").read_text())["iteration"] == 2


def test_usage_errors_are_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        train.main(["--config", str(_cfg(tmp_path)), "--bogus"])
    err = capsys.readouterr().err.strip().splitlines()
    assert info.value.code == 2 and len(err) == 1 and "unrecognized arguments: --bogus" in err[0]
    rc, err = _main([], capsys)
    _one_error(rc, err, "--config FILE (or --resume DIR) is required")


def test_dispatcher_commands(capsys):
    from torch_msql import cli
    assert cli.main(["trian"]) == 2
    assert "did you mean 'train'" in capsys.readouterr().err
    assert cli.main(["config-reference"]) == 0
    assert "| `learner.samples` |" in capsys.readouterr().out


def test_dispatcher_shares_the_options(tmp_path, capsys):
    """resume DIR and online take the shared options and exit statuses."""
    from torch_msql import cli
    assert cli.main(["resume", str(tmp_path / "missing")]) == 2
    assert capsys.readouterr().err.strip() == f"error: --resume: '{tmp_path / 'missing'}' is not a folder"
    assert cli.main(["online", "--config", str(_cfg(tmp_path)), "--set", "learner.betta=1"]) == 2
    assert "did you mean 'beta'" in capsys.readouterr().err
