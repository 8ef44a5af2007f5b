"""A plant of the user's own module in the current folder (``plant.target: "mymodule:factory"``)
imports under the ``torch-msql`` console script as it does under ``python -m torch_msql``: the
console script's sys.path[0] is its bin folder, not the current one."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from torch_msql.errors import ConfigError
from torch_msql.system.protocol import load_target

ROOT = Path(__file__).resolve().parents[2]
PLANT = '''
import torch

class Plant:
    batch, ninputs, noutputs = 1, 1, 1
    def reset(self):
        self.x = torch.zeros(1, 1, dtype=torch.float64)
        return self.x.clone()
    def step(self, u):
        self.x = 0.5 * self.x + u
        return self.x.clone()

def make():
    return Plant()
'''
# what pip writes for [project.scripts] torch-msql = "torch_msql.cli:main"
CONSOLE_SCRIPT = "import sys\nfrom torch_msql.cli import main\nif __name__ == '__main__':\n    sys.exit(main())\n"


def test_target_in_the_current_folder_imports_without_it_on_sys_path(tmp_path, monkeypatch):
    (tmp_path / "own_plant_cwd.py").write_text(PLANT)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    monkeypatch.delitem(sys.modules, "own_plant_cwd", raising=False)
    assert load_target("own_plant_cwd:make", "plant.target")().batch == 1
    sys.modules.pop("own_plant_cwd", None)


def test_a_missing_module_names_where_it_was_looked_for(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=r"plant.target: cannot import module 'nowhere_xyz' .*searched the "
                                          r"current folder"):
        load_target("nowhere_xyz:make", "plant.target")


@pytest.mark.slow
def test_console_script_runs_a_plant_from_the_current_folder(tmp_path):
    (tmp_path / "own_plant.py").write_text(PLANT)
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "torch-msql").write_text(CONSOLE_SCRIPT)
    cfg = {"name": "own", "plant": {"kind": "python", "target": "own_plant:make"},
           "reference": {"kind": "sinusoid", "freq_hz": 5.0, "T": 0.01}, "cost": {"gamma": 0.8},
           "learner": {"window": 1, "max_iterations": 1, "exploration": {"schedule": "bursts"}},
           "evaluation": {"steps": 20}, "logging": {"tensorboard": False}}
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(cfg))
    proc = subprocess.run([sys.executable, str(tmp_path / "bin" / "torch-msql"), "train", "--config", "cfg.yaml",
                           "--run-dir", "run"], cwd=tmp_path, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "run" / "result.json").is_file()
