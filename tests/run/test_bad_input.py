"""Bad input through the real command line: exit status 2, one line naming the key, nothing written.

One table of (base config, mutation, expected message fragment). Each case runs
``train.main([...])`` in-process from a fresh working folder and checks that no ``runs/`` folder
appeared; two of them also run as a subprocess (no traceback, one line on stderr).
"""

import copy
import os
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from torch_msql.run import experiment
from torch_msql.run import train_command as train

ROOT = Path(__file__).resolve().parents[2]
DELETE = object()

UPS = {
    "name": "bad",
    "plant": {"kind": "ups_inverter", "Ro": 50.0},
    "reference": {"kind": "sinusoid", "freq_hz": 50.0},
    "cost": {"Q": 0.1, "R": 0.001, "gamma": 0.009},
    "learner": {"samples": 30, "max_iterations": 3,
                "exploration": {"schedule": "window_start", "signal": "paper", "scale": 0.001}},
    "evaluation": {"steps": 50},
    "logging": {"tensorboard": False},
}
SS = {
    "name": "bad",
    "plant": {"kind": "state_space", "A": [[0.9, 0.2], [0.0, 0.7]], "B": [[0.0], [1.0]],
              "C": [[1.0, 0.0]]},
    "reference": {"kind": "sinusoid", "freq_hz": 5.0, "T": 0.01},
    "cost": {"Q": 1.0, "R": 0.1, "gamma": 0.8},
    "learner": {"samples": 30, "max_iterations": 3},
    "evaluation": {"steps": 50},
    "logging": {"tensorboard": False},
}
EXO = {**SS, "reference": {"kind": "exosystem", "F": [[0.9, 0.1], [-0.1, 0.9]], "w0": [0.0, 1.0],
                           "Cr": [[1.0, 0.0]]}}
NAN, INF = float("nan"), float("inf")

# (id, base, {dotted key: new value or DELETE}, fragment of the one-line message)
CASES = [
    ("unknown-top", UPS, {"seeed": 1}, "seeed: unknown key; did you mean 'seed'?"),
    ("unknown-nested", UPS, {"learner.betta": 1.0}, "learner.betta: unknown key; did you mean 'beta'?"),
    ("unknown-kind-key", UPS, {"plant.A": [[1.0]]}, "plant.A: unknown key"),
    ("plant-kind", UPS, {"plant.kind": "ups"}, "plant.kind: 'ups' is not one of"),
    ("schedule-typo", UPS, {"learner.exploration.schedule": "window-start"},
     "did you mean 'window_start'?"),
    ("name-type", UPS, {"name": 123}, "name: expected a string"),
    ("seed-float", UPS, {"seed": 1.5}, "seed: expected an integer"),
    ("gamma-zero", UPS, {"cost.gamma": 0.0}, "cost.gamma: 0.0 is outside (0, 1]"),
    ("gamma-big", UPS, {"cost.gamma": 1.5}, "cost.gamma: 1.5 is outside (0, 1]"),
    ("gamma-string", UPS, {"cost.gamma": "abc"}, "cost.gamma: expected a number, got the string"),
    ("gamma-bool", UPS, {"cost.gamma": True}, "cost.gamma: expected a number, got a boolean"),
    ("gamma-one-sinusoid", UPS, {"cost.gamma": 1.0}, "cost.gamma: sqrt(gamma) F is not stable"),
    ("gamma-list-length", UPS, {"plant.Ro": [40.0, 50.0], "cost.gamma": [0.1, 0.2, 0.3]},
     "gives 2 episodes but others give 3"),
    ("ups-list-lengths", UPS, {"plant.Ro": [40.0, 50.0, 60.0], "plant.Lf": [3e-3, 4e-3]},
     "plant.Lf: gives 2 episodes but others give 3"),
    ("Q-negative", UPS, {"cost.Q": -1.0}, "cost.Q: must be positive definite"),
    ("R-not-pd", SS, {"cost.R": [[0.0]]}, "cost.R: must be positive definite"),
    ("Q-asymmetric", EXO, {"reference.Cr": [[1.0, 0.0], [0.0, 1.0]], "plant.C": [[1.0, 0.0], [0.0, 1.0]],
                           "cost.Q": [[1.0, 0.5], [0.0, 1.0]]}, "cost.Q: must be symmetric"),
    ("Q-wrong-size", UPS, {"cost.Q": [[1.0, 0.0], [0.0, 1.0]]},
     "cost.Q: expected a scalar or a (1, 1) matrix"),
    ("A-not-square", SS, {"plant.A": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]}, "plant.A: expected shape (3, 3)"),
    ("A-nan", SS, {"plant.A": [[NAN, 0.0], [0.0, 0.5]]}, "plant.A: expected finite numbers"),
    ("A-inf", SS, {"plant.A": [[INF, 0.0], [0.0, 0.5]]}, "plant.A: expected finite numbers"),
    ("A-ragged", SS, {"plant.A": [[1.0, 2.0], [3.0]]},
     "plant.A: expected numbers in nested lists of equal length"),
    ("A-empty", SS, {"plant.A": []}, "plant.A: expected a matrix"),
    ("A-string-entry", SS, {"plant.A": [["1+2j", 0.0], [0.0, 0.5]]}, "plant.A: expected"),
    ("A-missing", SS, {"plant.A": DELETE}, "plant.A: required key is missing"),
    ("A-quoted-entry", SS, {"plant.A": [["0.9", 0.2], [0.0, 0.7]]},
     "plant.A: expected numbers, got the string '0.9'"),
    ("T-quoted", SS, {"reference.T": "0.01"}, "reference.T: expected a number, got the string '0.01'"),
    ("A-bool-entry", SS, {"plant.A": [[True, 0.0], [0.0, 0.5]]}, "plant.A: expected numbers, got a boolean"),
    ("A-huge-nan", SS, {"plant.A": [[NAN] * 50] * 50}, "plant.A: expected finite numbers, got [[nan, nan"),
    ("B-rows", SS, {"plant.B": [[1.0]]}, "plant.B: expected shape (2, 1)"),
    ("C-columns", SS, {"plant.C": [[1.0, 0.0, 0.0]]}, "plant.C: expected shape (1, 2)"),
    ("plant-batch-lengths", SS, {"plant.A": [[[0.9, 0.2], [0.0, 0.7]]] * 2, "plant.B": [[[0.0], [1.0]]] * 3},
     "gives 2 episodes but others give 3"),
    ("x0-length", SS, {"plant.x0": [1.0, 2.0, 3.0]}, "plant.x0: expected shape (2,)"),
    ("unobservable", SS, {"plant.A": [[0.5, 0.0], [0.0, 0.6]], "plant.C": [[0.0, 1.0]]},
     "plant: (A, C) is not observable"),
    ("not-stabilizable", SS, {"plant.A": [[1.2, 0.0], [0.0, 0.5]], "plant.C": [[1.0, 1.0]]},
     "plant: (A, B) is not stabilizable"),
    ("window-short", SS, {"learner.window": 1},
     "learner.window: 1 is shorter than the observability index 2"),
    ("window-zero", SS, {"learner.window": 0}, "learner.window: 0 is outside [1, inf)"),
    ("samples-few", SS, {"learner.samples": 10}, "learner.samples: 10 rows cannot determine the 28 unknowns"),
    ("max-iterations-zero", SS, {"learner.max_iterations": 0}, "learner.max_iterations: 0 is outside"),
    ("tol-negative", SS, {"learner.tol": -1.0}, "learner.tol: -1.0 is outside (0, inf)"),
    ("beta-negative", SS, {"learner.beta": -1.0}, "learner.beta: -1.0 is outside [0, inf)"),
    ("divergence-limit", SS, {"learner.divergence_limit": 0.5},
     "learner.divergence_limit: 0.5 is outside (1, inf)"),
    ("initial-gain-shape", SS, {"learner.initial_gain": [[0.0, 0.0]]},
     "learner.initial_gain: expected shape (1, 6)"),
    ("initial-gain-episodes", SS, {"learner.initial_gain": [[[0.0] * 6]] * 3},
     "learner.initial_gain: gives 3 episodes but the plant gives 1"),
    ("initial-kernel-episodes", SS, {"learner.initial_kernel": [[[1.0 * (i == j) for j in range(7)]
                                                                 for i in range(7)]] * 3},
     "learner.initial_kernel: gives 3 episodes but the plant gives 1"),
    ("critic-gain-mlp-actor", SS, {"learner.method": "critic", "learner.initial_gain": [[0.0] * 6],
                                   "learner.critic": {"linear_actor": False}},
     "learner.initial_gain: needs learner.critic.linear_actor: true"),
    ("tail", SS, {"evaluation.tail": 1.5}, "evaluation.tail: 1.5 is outside (0, 1]"),
    ("sinusoid-no-T", SS, {"reference.T": DELETE}, "reference.T: a sinusoid needs the sampling period"),
    ("amplitude-inf", UPS, {"reference.amplitude": INF}, "reference.amplitude: must be finite"),
    ("plant-T-zero", UPS, {"plant.T": 0.0}, "plant.T: 0.0 is outside (0, inf)"),
    ("F-not-square", EXO, {"reference.F": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]},
     "reference.F: expected shape (3, 3)"),
    ("w0-length", EXO, {"reference.w0": [1.0]}, "reference.w0: expected shape (2,)"),
    ("Cr-outputs", EXO, {"reference.Cr": [[1.0, 0.0], [0.0, 1.0]]},
     "reference.Cr: gives a reference of size 2 but the plant has p = 1"),
    ("F-unstable", EXO, {"reference.F": [[1.2, 0.0], [0.0, 1.2]]}, "cost.gamma: sqrt(gamma) F is not stable"),
    ("noise-negative", UPS, {"noise.measurement": -0.1}, "noise.measurement: -0.1 is outside [0, inf)"),
    ("noise-list-length", UPS, {"plant.Ro": [40.0, 50.0], "noise.process": [0.0, 0.1, 0.2]},
     "(plant: 2, noise.process: 3); lists must have one entry per episode"),
    ("noise-unknown", UPS, {"noise.sigma": 0.1}, "noise.sigma: unknown key"),
    ("section-not-mapping", UPS, {"learner": [1, 2]}, "learner: expected a mapping of keys"),
]


def _mutated(base: dict, changes: dict) -> dict:
    cfg = copy.deepcopy(base)
    for dotted, value in changes.items():
        *path, last = dotted.split(".")
        node = cfg
        for key in path:
            node = node.setdefault(key, {})
        if value is DELETE:
            node.pop(last, None)
        else:
            node[last] = value
    return cfg


def _run_cli(tmp_path, monkeypatch, capsys, text: str, extra=()):
    """main() on a config text from an empty working folder: (rc, stderr lines, stdout)."""
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    (work / "cfg.yaml").write_text(text)
    rc = train.main(["--config", "cfg.yaml", *extra])
    out = capsys.readouterr()
    return rc, out.err.strip().splitlines(), out.out, work


def _assert_one_line_error(rc, err, fragment, work):
    assert rc == 2, err
    assert len(err) == 1, err
    assert err[0].startswith("error: "), err
    assert fragment in err[0], err[0]
    assert "Traceback" not in err[0] and len(err[0]) < 400
    assert sorted(p.name for p in work.iterdir()) == ["cfg.yaml"], "something was written"


@pytest.mark.parametrize("base,changes,fragment", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_config_exits_2_with_one_line(tmp_path, monkeypatch, capsys, base, changes, fragment):
    text = yaml.safe_dump(_mutated(base, changes))
    rc, err, _, work = _run_cli(tmp_path, monkeypatch, capsys, text)
    _assert_one_line_error(rc, err, fragment, work)


@pytest.mark.parametrize("text,fragment", [
    ("a: [1, 2\n", "not valid YAML"),
    ("- 1\n- 2\n", "config: expected a mapping of keys, got list"),
    ("!!python/object/apply:os.system ['echo pwned']\n", "not valid YAML"),   # safe loader only
], ids=["invalid-yaml", "not-a-mapping", "python-tag"])
def test_bad_yaml_exits_2(tmp_path, monkeypatch, capsys, text, fragment):
    rc, err, _, work = _run_cli(tmp_path, monkeypatch, capsys, text)
    _assert_one_line_error(rc, err, fragment, work)


def test_missing_config_file(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    rc = train.main(["--config", "nope.yaml"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "config file 'nope.yaml' does not exist" in err[0]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(torch.cuda.is_available(), reason="only without a CUDA device")
def test_cuda_without_device(tmp_path, monkeypatch, capsys):
    rc, err, _, work = _run_cli(tmp_path, monkeypatch, capsys, yaml.safe_dump({**UPS, "device": "cuda"}))
    _assert_one_line_error(rc, err, "device: 'cuda' was asked for but no CUDA device", work)


def test_non_empty_run_dir_is_left_alone(tmp_path, monkeypatch, capsys):
    """A good config with a non-empty --run-dir: exit 2 and the folder's files are untouched."""
    run_dir = tmp_path / "taken"
    run_dir.mkdir()
    (run_dir / "result.json").write_text('{"mine": 1}')
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in run_dir.iterdir()}
    rc, err, _, work = _run_cli(tmp_path, monkeypatch, capsys, yaml.safe_dump(UPS),
                                extra=("--run-dir", str(run_dir)))
    _assert_one_line_error(rc, err, "--run-dir", work)
    assert "is not empty; nothing was written" in err[0]
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in run_dir.iterdir()} == before


def test_internal_error_exit_1_traceback_only_with_debug(tmp_path, monkeypatch, capsys):
    """An internal fault (here: a learner that raises) is exit 1, one line; --debug shows it all."""
    def broken(*args, **kwargs):
        raise RuntimeError("simulated internal fault")
    monkeypatch.setattr(experiment, "build_learner", broken)
    rc, err, _, _ = _run_cli(tmp_path, monkeypatch, capsys, yaml.safe_dump(UPS))
    assert rc == 1 and len(err) == 1
    assert err[0].startswith("internal error: RuntimeError: simulated internal fault")
    monkeypatch.chdir(tmp_path)
    rc = train.main(["--config", "work/cfg.yaml", "--debug"])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback (most recent call last)" in err


@pytest.mark.parametrize("changes,fragment", [
    ({"plant.A": [[1.2, 0.0], [0.0, 0.5]], "plant.C": [[1.0, 1.0]]}, "(A, B) is not stabilizable"),
], ids=["stabilizable"])
@pytest.mark.slow
def test_bad_config_subprocess(tmp_path, changes, fragment):
    """The real process: exit 2, exactly one line on stderr, nothing on stdout, no runs/."""
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(yaml.safe_dump(_mutated(SS, changes)))
    proc = subprocess.run([sys.executable, "-m", "torch_msql.train", "--config", str(cfg)],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0], proc.stderr
    assert proc.stdout == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cfg.yaml"]


def test_run_name_cannot_leave_runs(tmp_path, monkeypatch, capsys):
    """A name like ../../etc is sanitized: the run folder is created inside runs/."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump({**UPS, "name": "../../etc/passwd"}))
    assert train.main(["--config", "cfg.yaml"]) == 0
    capsys.readouterr()
    runs = (tmp_path / "runs").resolve()
    made = [p for p in runs.iterdir()]
    assert len(made) == 1 and made[0].resolve().parent == runs
    assert ".." not in made[0].name and "/" not in made[0].name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cfg.yaml", "runs"]
    assert json.loads((made[0] / "result.json").read_text())["run_state"] == "completed"
