"""A validation model checked against the data: its one-step prediction residual on the measured
u, y (torch_msql.system.validation). A wrong sampling period is a warning in train and a refusal
in fit; the right model passes, noise-free and under measurement noise 1e-3 (the level of the
project's noise tests).

The data are simulated here in numpy (exact zero-order hold by scipy's expm), or come from the
worked example's env with its bus out of reach (then the paper's linear inverter)."""

import csv
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import torch
import yaml

from torch_msql.run import train_command as train
from torch_msql.run import fit
from torch_msql.run.build import build_problem
from torch_msql.run.config import apply_overrides, resolve_config
from torch_msql.system.validation import NOISE_SLACK, RESIDUAL_FLOOR, prediction_residual

gym = pytest.importorskip("gymnasium")
EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
PERIOD, FREQ = 1e-4, 50.0


def _inverter(T: float, Ro: float = 50.0):
    """The paper's inverter (SPEC section 1) sampled at ``T``: A (2, 2), B (2, 1), C (1, 2)."""
    Lf, Cf, r = 3.56e-3, 9.92e-6, 0.4
    Ac = np.array([[-1 / (Ro * Cf), 1 / Cf], [-1 / Lf, -r / Lf]])
    E = scipy.linalg.expm(np.block([[Ac, np.array([[0.0], [1 / Lf]])], [np.zeros((1, 3))]]) * T)
    return E[:2, :2], E[:2, 2:], np.array([[1.0, 0.0]])


def _log(samples: int = 400, noise: float = 0.0, seed: int = 0) -> np.ndarray:
    """A log (samples, 4) of columns u, y, r, w1, w2 of the inverter at PERIOD: a 50 Hz sine of
    amplitude 1 plus white noise as the input, y with measurement noise of std ``noise``."""
    A, B, C = _inverter(PERIOD)
    c, s = np.cos(2 * np.pi * FREQ * PERIOD), np.sin(2 * np.pi * FREQ * PERIOD)
    F = np.array([[c, s], [-s, c]])
    rng = np.random.default_rng(seed)
    x, w, rows = np.zeros(2), np.array([0.0, 1.0]), []
    for _ in range(samples):
        u = w[:1] + 0.3 * rng.standard_normal(1)
        y = C @ x + noise * rng.standard_normal(1)
        rows.append([*u, *y, w[0], *w])
        x, w = A @ x + B @ u, F @ w
    return np.array(rows)


def _model_problem(T: float):
    """A TrackingProblem of the inverter model at ``T`` (the validation side), window 2."""
    cfg = resolve_config({"plant": {"kind": "ups_inverter", "T": T},
                          "reference": {"kind": "sinusoid", "freq_hz": FREQ, "T": PERIOD},
                          "logging": {"tensorboard": False}})
    return build_problem(cfg)


def _windows(log: np.ndarray, N: int = 2):
    u, y = torch.tensor(log[:, :1]), torch.tensor(log[:, 1:2])
    k = np.arange(N, len(log))
    phi = torch.cat([*(u[k - 1 - i] for i in range(N)), *(y[k - 1 - i] for i in range(N))], -1)
    return phi.unsqueeze(0), y[k].unsqueeze(0)


@pytest.mark.parametrize("noise", [0.0, 1e-3])
def test_the_right_model_fits_and_a_wrong_period_does_not(noise):
    """Noise-free the right model predicts to rounding; under noise its residual stays within
    the bound noise explains; a model sampled at twice the period is refuted either way."""
    phi, y = _windows(_log(noise=noise))
    right = prediction_residual(_model_problem(PERIOD), phi, y)
    wrong = prediction_residual(_model_problem(2 * PERIOD), phi, y)
    assert not bool(right.mismatch[0]) and bool(wrong.mismatch[0])
    if noise == 0:
        assert float(right.relative[0]) < 1e-12 < RESIDUAL_FLOOR
    else:
        assert float(right.relative[0]) <= float(right.bound[0]) * float(right.best[0])
    assert float(wrong.relative[0]) > 10 * max(RESIDUAL_FLOOR, float(wrong.bound[0]) * float(wrong.best[0]))
    assert NOISE_SLACK >= 1.0


def _example_config(T_model: float, noise: float) -> dict:
    sys.path.insert(0, str(EXAMPLES))
    import saturating_inverter as ex
    return apply_overrides(ex.CONFIG, ["plant.kwargs=[{v_dc: 1000000000.0}]", f"validation.T={T_model!r}",
                                       f"reference.T={PERIOD!r}", "learner.max_iterations=3",
                                       "evaluation.steps=100", f"noise.measurement={noise!r}"])


@pytest.mark.parametrize("noise", [0.0, 1e-3])
def test_train_with_the_right_model_has_no_warning(tmp_path, capsys, noise):
    result = train.run_experiment(_example_config(PERIOD, noise), tmp_path / "run")
    check = result["validation_check"]
    assert check["mismatch"] == [False] and check["warning"] is None and check["rows"] >= 100
    assert "warning:" not in capsys.readouterr().out


def test_train_with_a_wrong_period_warns_in_one_line(tmp_path, capsys):
    result = train.run_experiment(_example_config(2 * PERIOD, 0.0), tmp_path / "run")
    check = result["validation_check"]
    assert check["mismatch"] == [True] and check["residual"][0] > 1e-3
    assert "validation model does not fit" in check["warning"] and "\n" not in check["warning"]
    out = capsys.readouterr().out
    lines = [line for line in out.splitlines() if line.startswith("warning:")]
    assert len(lines) == 1 and f"relative residual {check['residual'][0]:.3g}" in lines[0]
    assert "validation (its T" in lines[0]


def _write(tmp_path, log, T_model: float):
    data = tmp_path / "log.csv"
    with open(data, "w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(["u1", "y1", "r1", "w1", "w2"])
        out.writerows([[repr(float(v)) for v in row] for row in log])
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(yaml.safe_dump({"name": "fit", "cost": {"Q": 0.1, "R": 0.001, "gamma": 0.5},
                                   "learner": {"window": 2, "max_iterations": 60},
                                   "validation": {"kind": "ups_inverter", "T": T_model},
                                   "logging": {"tensorboard": False}}))
    return cfg, data


def test_fit_refuses_a_model_with_the_wrong_period_writing_nothing(tmp_path, capsys):
    cfg, data = _write(tmp_path, _log(), 2 * PERIOD)
    assert fit.main(["--config", str(cfg), "--data", str(data), "--run-dir", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "the validation model does not fit the log" in err and "relative residual" in err
    assert "validation.T" in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("noise", [0.0, 1e-3])
def test_fit_accepts_the_right_model(tmp_path, capsys, noise):
    cfg, data = _write(tmp_path, _log(noise=noise), PERIOD)
    code = fit.main(["--config", str(cfg), "--data", str(data), "--run-dir", str(tmp_path / "run")])
    assert code == 0, capsys.readouterr().err
    assert (tmp_path / "run" / "result.json").exists()
