"""The command line end to end on tiny configs, in a subprocess and in-process."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from torch_msql.run import train_command as train

ROOT = Path(__file__).resolve().parents[2]

TINY = {
    "name": "tiny",
    "plant": {"kind": "ups_inverter", "Ro": [45.0, 55.0]},
    "reference": {"kind": "sinusoid", "freq_hz": 50.0},
    "cost": {"Q": 0.1, "R": 0.001, "gamma": 0.009},
    "learner": {"samples": 30, "max_iterations": 10,
                "exploration": {"schedule": "window_start", "signal": "paper", "scale": 0.001}},
    "evaluation": {"steps": 200},
}


def _write(tmp_path, cfg, name="cfg.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.mark.slow
def test_cli_subprocess_writes_result_and_events(tmp_path):
    cfg = _write(tmp_path, TINY)
    run_dir = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "torch_msql.train", "--config", str(cfg),
                           "--run-dir", str(run_dir)], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "max|H - H*|" in proc.stdout
    result = json.loads((run_dir / "result.json").read_text())
    for key in ("H", "K", "H_star", "K_star", "converged", "iterations", "transitions", "history",
                "wall_time_s"):
        assert key in result
    assert len(result["H"]) == 2 and len(result["H"][0]) == 7
    assert len(result["K"][0]) == 1 and len(result["K"][0][0]) == 6
    assert all(result["converged"])
    assert max(result["H_error"]) < 1e-8
    first = result["history"][0]
    assert set(first) >= {"N_j", "dH", "H_error", "K_error"} and len(first["dH"]) == 2
    assert list(run_dir.glob("events.out.tfevents.*"))
    assert yaml.safe_load((run_dir / "config.yaml").read_text())["learner"]["beta"] == 4.0


def test_cli_refuses_a_non_empty_run_dir(tmp_path, capsys):
    cfg = _write(tmp_path, TINY)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "keep.txt").write_text("precious")
    assert train.main(["--config", str(cfg), "--run-dir", str(run_dir)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert [p.name for p in run_dir.iterdir()] == ["keep.txt"]
    assert (run_dir / "keep.txt").read_text() == "precious"


def test_cli_bad_config_exits_2_and_writes_nothing(tmp_path, capsys):
    bad = dict(TINY, learner=dict(TINY["learner"], betta=4.0))
    cfg = _write(tmp_path, bad)
    run_dir = tmp_path / "run"
    assert train.main(["--config", str(cfg), "--run-dir", str(run_dir)]) == 2
    err = capsys.readouterr().err
    assert "learner.betta" in err and "did you mean 'beta'" in err
    assert not run_dir.exists()


def test_shipped_configs_resolve():
    from torch_msql.run.build import build_problem
    from torch_msql.run.config import load_config
    for path in sorted((ROOT / "configs").glob("*.yaml")):
        build_problem(load_config(path))


def test_docs_config_reference_is_current(monkeypatch):
    """docs/reference/config.md's table is generated from the schema: regenerate with python -m torch_msql.run.config.
    (The tests turn logging.figures off by default, conftest.py; the table shows the real default.)"""
    from torch_msql.run.config import SCHEMA, reference_markdown
    monkeypatch.setattr(SCHEMA.fields["logging"].fields["figures"], "default", True)
    readme = (ROOT / "docs" / "reference" / "config.md").read_text()
    block = readme.split("<!-- config-reference:start -->\n")[1].split("\n<!-- config-reference:end -->")[0]
    assert block == reference_markdown()


def test_summary_notes_when_the_discounted_optimum_does_not_stabilize(tmp_path, capsys):
    """a = 1.2, heavy R and gamma 0.5: sqrt(gamma) a < 1, so the discounted optimum barely acts
    and leaves the plant unstable (radius close to 1.2 by the scalar Riccati equation)."""
    from torch_msql.run.config import resolve_config
    cfg = resolve_config({
        "name": "unstable_optimum",
        "plant": {"kind": "state_space", "A": [[1.2]], "B": [[1.0]], "C": [[1.0]]},
        "reference": {"kind": "sinusoid", "freq_hz": 1.0, "T": 0.01},
        "cost": {"Q": 1.0, "R": 100.0, "gamma": 0.5},
        "learner": {"window": 1, "samples": 20, "max_iterations": 5},
        "evaluation": {"steps": 20},
    })
    result = train.run_experiment(cfg, tmp_path / "run")
    radius = result["closed_loop_radius"]["optimal"][0]
    assert 1.0 < radius < 1.2
    assert "K* itself does not stabilize the plant" in capsys.readouterr().out
