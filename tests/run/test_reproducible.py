"""What is bit-for-bit reproducible, measured on configs/paper.yaml: on one machine (same torch
and MKL build, same environment), result.json (timing fields aside) is identical between runs
in one process, between processes, and for 1 and 2 torch threads. Across machines it is not
promised: MKL picks its code path by CPU (on this AMD EPYC, MKL_CBWR=COMPATIBLE moves
max|H - H*| from 1.8e-12 to 7.5e-12), so other CPUs agree to rounding, not to the bit."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torch_msql.run import experiment
from torch_msql.run import train_command as train
from torch_msql.run.config import load_config

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.yaml"


def _strip(result: dict) -> str:
    """result.json's content without the timing fields, as canonical JSON text."""
    return json.dumps({k: v for k, v in result.items() if k not in experiment.TIMING_FIELDS}, sort_keys=True)


def _paper():
    config = load_config(PAPER)
    config["logging"]["tensorboard"] = False
    return config


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> str:
    return _strip(train.run_experiment(_paper(), tmp_path_factory.mktemp("ref") / "run", echo=False))


@pytest.mark.parametrize("threads", [1, 2])
def test_same_process_any_of_1_or_2_threads(tmp_path, reference, threads):
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(threads)
        assert _strip(train.run_experiment(_paper(), tmp_path / "run", echo=False)) == reference
    finally:
        torch.set_num_threads(before)


@pytest.mark.slow
@pytest.mark.parametrize("threads", ["1", "2"])
def test_another_process(tmp_path, reference, threads):
    run_dir = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": threads}
    subprocess.run([sys.executable, "-m", "torch_msql.train", "--config", str(PAPER), "--run-dir",
                    str(run_dir), "--set", "logging.tensorboard=false"], cwd=tmp_path, env=env,
                   check=True, capture_output=True, timeout=300)
    assert _strip(json.loads((run_dir / "result.json").read_text())) == reference
