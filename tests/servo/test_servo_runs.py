"""The servo formulation end to end, as a user meets it: train at default settings from K = 0 at
gamma 1, export the controller, and close it around the true plant in plain numpy (a zero-order
hold by scipy, nothing of the learner's), then look at RMS(e)/RMS(r). Also the load step, the
lqt note and the refusals of the command line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

from servo_plants import SERVO_PLANTS, servo_config
from torch_msql.run.config import load_config, resolve_config
from torch_msql.run.experiment import run_experiment
from torch_msql.run.export import export_npz

ROOT = Path(__file__).resolve().parents[2]


def _zoh(Ac, Bc, T):
    """Exact discretization by one matrix exponential (Van Loan), independently of the project."""
    Ac, Bc = np.asarray(Ac, float), np.asarray(Bc, float)
    n, m = Bc.shape
    E = scipy.linalg.expm(np.block([[Ac, Bc], [np.zeros((m, n + m))]]) * T)
    return E[:n, :n], E[:n, n:]


def _reference(spec: dict, T: float):
    """(F, w0, Cr) of a config's reference section, written out again."""
    if spec["kind"] == "sinusoid":
        wT = 2 * np.pi * spec["freq_hz"] * T
        F = np.array([[np.cos(wT), np.sin(wT)], [-np.sin(wT), np.cos(wT)]])
        ph = spec.get("phase", 0.0)
        return F, spec["amplitude"] * np.array([np.sin(ph), np.cos(ph)]), np.array([[1.0, 0.0]])
    return np.asarray(spec["F"], float), np.asarray(spec["w0"], float), np.asarray(spec["Cr"], float)


def closed_loop_ratio(npz: Path, A, B, C, F, w0, Cr, steps: int, tail: int) -> float:
    """The exported controller (s[k+1] = A s + B [y; w], u = C s + D [y; w]) around the true plant
    from rest: steady-state RMS(e)/RMS(r) over the last ``tail`` samples."""
    c = np.load(npz)
    x, s, w = np.zeros(A.shape[0]), np.zeros(c["A"].shape[0]), np.asarray(w0, float)
    e, r = [], []
    for _ in range(steps):
        y = C @ x
        yw = np.concatenate([y, w])
        u = c["C"] @ s + c["D"] @ yw
        e.append(y - Cr @ w), r.append(Cr @ w)
        x, s, w = A @ x + B @ u, c["A"] @ s + c["B"] @ yw, F @ w
    e, r = np.array(e)[-tail:], np.array(r)[-tail:]
    return float(np.sqrt((e ** 2).sum(-1).mean() / (r ** 2).sum(-1).mean()))


def _relative_K_error(result: dict) -> float:
    K, K_star = np.asarray(result["K"][0]), np.asarray(result["K_star"][0])
    return float(np.abs(K - K_star).max() / np.abs(K_star).max())


def _train(raw: dict, tmp_path: Path) -> tuple[dict, Path]:
    cfg = resolve_config(raw)
    cfg["logging"]["figures"] = False
    result = run_experiment(cfg, root=tmp_path / "runs", echo=False)
    (run_dir,) = (tmp_path / "runs").iterdir()
    return result, run_dir


def _inverter():
    """The continuous model of the paper's inverter (SPEC section 1), written out again."""
    Lf, Cf, r, Ro = 3.56e-3, 9.92e-6, 0.4, 50.0
    return [[-1 / (Ro * Cf), 1 / Cf], [-1 / Lf, -r / Lf]], [[0.0], [1 / Lf]], [[1.0, 0.0]]


def test_servo_config_learns_K_star_and_the_exported_controller_tracks(tmp_path):
    """configs/servo.yaml (the inverter, servo at gamma 1, defaults otherwise) from K = 0: ok, K within
    1e-6 of the error system's K*, and the exported controller around the true plant tracks the
    50 Hz reference to RMS(e)/RMS(r) <= 1e-9 (the loop's transient is gone after 100 samples)."""
    result, run_dir = _train(load_config(ROOT / "configs" / "servo.yaml"), tmp_path)
    assert result["status"] == ["ok"]
    assert _relative_K_error(result) <= 1e-6
    npz = export_npz(run_dir, tmp_path / "controller.npz") and tmp_path / "controller.npz"
    Ac, Bc, C = _inverter()
    A, B = _zoh(Ac, Bc, 1e-4)
    F, w0, Cr = _reference({"kind": "sinusoid", "freq_hz": 50.0, "amplitude": 1.0}, 1e-4)
    assert closed_loop_ratio(npz, A, B, np.asarray(C), F, w0, Cr, 4000, 2000) <= 1e-9
    assert result["tracking"]["ratio"][0] <= 1e-9 and result["formulation"] == "servo"


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SERVO_PLANTS))
def test_textbook_plants_learn_K_star_and_track(name, tmp_path):
    """A set point, a sinusoid on a plant with an integrator, an open-loop unstable plant and a 2x2
    MIMO plant, in their own units, at default settings from K = 0: ok within 1e-6 of K*, and the
    exported controller tracks to 1e-9 around the true plant."""
    raw = servo_config(name)
    result, run_dir = _train(raw, tmp_path)
    assert result["status"] == ["ok"], result["status_detail"][0]["message"]
    assert _relative_K_error(result) <= 1e-6
    npz = tmp_path / "controller.npz"
    export_npz(run_dir, npz)
    plant = raw["plant"]
    A, B = _zoh(plant["Ac"], plant["Bc"], plant["T"])
    F, w0, Cr = _reference(raw["reference"], plant["T"])
    # long enough for the slowest of these loops (closed-loop radius up to ~0.98) to settle
    assert closed_loop_ratio(npz, A, B, np.asarray(plant["C"], float), F, w0, Cr, 6000, 1250) <= 1e-9


@pytest.mark.slow
def test_servo_keeps_tracking_after_a_load_step_where_lqt_drifts(tmp_path):
    """The inverter's Ro halved (50 -> 25 ohm) after learning, no relearning: the servo controller
    still tracks (internal model), the lqt controller of configs/paper.yaml tracks worse."""
    Ac, Bc, C = _inverter()
    Lf, Cf, r = 3.56e-3, 9.92e-6, 0.4
    Ac_after = [[-1 / (25.0 * Cf), 1 / Cf], [-1 / Lf, -r / Lf]]
    F, w0, Cr = _reference({"kind": "sinusoid", "freq_hz": 50.0, "amplitude": 1.0}, 1e-4)
    ratios = {}
    for name in ("servo", "paper"):
        result, run_dir = _train(load_config(ROOT / "configs" / f"{name}.yaml"), tmp_path / name)
        npz = tmp_path / f"{name}.npz"
        export_npz(run_dir, npz)
        for label, plant_Ac in (("before", Ac), ("after", Ac_after)):
            A, B = _zoh(plant_Ac, Bc, 1e-4)
            ratios[name, label] = closed_loop_ratio(npz, A, B, np.asarray(C), F, w0, Cr, 6000, 2000)
    assert ratios["servo", "after"] <= 1e-6
    assert ratios["paper", "after"] > ratios["paper", "before"] > 0.05


def test_lqt_summary_says_when_K_star_does_not_track(tmp_path, capsys):
    cfg = resolve_config(load_config(ROOT / "configs" / "paper.yaml"))
    cfg["logging"]["figures"] = False
    run_experiment(cfg, root=tmp_path / "runs", echo=True)
    out = capsys.readouterr().out
    assert "K* does not track at these weights" in out and "cost.formulation: servo" in out


@pytest.mark.parametrize("change, match", [
    ({"learner": {"method": "critic"}}, "servo is learned by value_iteration"),
    ({"plant": {"kind": "continuous", "Ac": [[-1.0, 0.0], [0.0, -2.0]], "Bc": [[1.0], [1.0]],
                "C": [[1.0, 0.0], [0.0, 1.0]], "T": 0.1},
      "reference": {"kind": "exosystem", "F": [[1.0, 0.0], [0.0, 1.0]], "w0": [1.0, 1.0],
                    "Cr": [[1.0, 0.0], [0.0, 1.0]]}}, "p = 2 outputs and m = 1 inputs"),
    ({"learner": {"window": 2}}, "learner.window: 2 is shorter than the observability index 4 of the servo"),
])
def test_servo_refusals_on_the_command_line(change, match, tmp_path, capsys, monkeypatch):
    """One line naming the cause, exit status 2, nothing written under runs/."""
    import yaml
    from torch_msql.train import main
    raw = load_config(ROOT / "configs" / "servo.yaml")
    for key, value in change.items():
        raw[key] = value if key in ("plant", "reference") else {**raw.get(key, {}), **value}
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(raw))
    monkeypatch.chdir(tmp_path)
    assert main(["--config", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and __import__("re").search(match, err[0]), err
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_result_json_carries_the_internal_model(tmp_path):
    result, run_dir = _train(load_config(ROOT / "configs" / "servo.yaml"), tmp_path)
    saved = json.loads((run_dir / "result.json").read_text())
    a = np.asarray(saved["internal_model"]["a"][0])
    theta = 2 * np.pi * 50.0 * 1e-4
    np.testing.assert_allclose(a, [1.0, -2 * np.cos(theta)], rtol=0, atol=1e-12)


# -- the other doors: plants without a model (python, gymnasium) and a recorded log ----------------
HIDDEN = ROOT / "tests" / "system"


def _hidden_validation(seeds):
    import sys
    sys.path.insert(0, str(HIDDEN))
    from hidden_plants import matrices
    A, B, C = zip(*(matrices(s) for s in seeds))
    return {"kind": "state_space", **{k: [M.tolist() for M in Ms] for k, Ms in zip("ABC", (A, B, C))}}, (A, B, C)


@pytest.mark.slow
@pytest.mark.parametrize("plant, learner", [
    ({"kind": "python", "target": "hidden_plants:make_batch", "kwargs": {"seeds": [0, 1]}}, {}),
    # one physical trajectory per env (no save/restore): bursts, with beta 1 (beta 4's longer
    # windows under the first gains trip the guard, whose message names learner.beta)
    ({"kind": "gymnasium", "env": "hidden_plants:HiddenLinearEnv", "kwargs": [{"seed": 0}, {"seed": 1}]},
     {"beta": 1.0, "exploration": {"schedule": "bursts"}}),
], ids=["python", "gymnasium"])
def test_servo_on_plants_without_a_model(plant, learner, tmp_path, monkeypatch):
    """The learner sees the hidden plants only through reset/step; v and e are formed from the u it
    applies and the y it gets. K reaches the validation model's error-system K* within 1e-6, and the
    exported controller tracks the hidden plant (its matrices, closed in plain numpy)."""
    monkeypatch.syspath_prepend(str(HIDDEN))
    validation, (As, Bs, Cs) = _hidden_validation((0, 1))
    T = 1e-3
    raw = {"name": "hidden", "plant": plant, "validation": validation,
           "reference": {"kind": "sinusoid", "T": T, "freq_hz": 50.0, "amplitude": 1.0},
           "cost": {"Q": 1.0, "R": 0.01, "gamma": 1.0, "formulation": "servo"},
           "learner": {"max_iterations": 100, **learner}, "logging": {"tensorboard": False}}
    result, run_dir = _train(raw, tmp_path)
    assert result["status"] == ["ok", "ok"], [d["message"] for d in result["status_detail"]]
    F, w0, Cr = _reference(raw["reference"], T)
    for b in (0, 1):
        K, K_star = np.asarray(result["K"][b]), np.asarray(result["K_star"][b])
        assert np.abs(K - K_star).max() <= 1e-6 * np.abs(K_star).max()
        npz = tmp_path / f"c{b}.npz"
        export_npz(run_dir, npz, episode=b)
        assert closed_loop_ratio(npz, As[b], Bs[b], Cs[b], F, w0, Cr, 4000, 1000) <= 1e-9


def _inverter_log(path: Path, samples: int, seed: int = 0) -> Path:
    """White noise into the inverter (zero-order hold by scipy) tracking nothing: u, y, r, w logged."""
    import csv
    Ac, Bc, C = _inverter()
    A, B = _zoh(Ac, Bc, 1e-4)
    F, w, Cr = _reference({"kind": "sinusoid", "freq_hz": 50.0, "amplitude": 1.0}, 1e-4)
    rng, x = np.random.default_rng(seed), np.zeros(2)
    with open(path, "w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(["u1", "y1", "r1", "w1", "w2"])
        for _ in range(samples):
            u = rng.standard_normal(1)
            out.writerow([repr(float(v)) for v in (*u, *(np.asarray(C) @ x), *(Cr @ w), *w)])
            x, w = A @ x + B @ u, F @ w
    return path


@pytest.mark.slow
@pytest.mark.parametrize("method", ["value_iteration", "identify"])
def test_fit_learns_the_servo_controller_from_a_log(method, tmp_path):
    """torch-msql fit under servo: the log's u becomes v = phi(q) u with phi from the fitted reference
    generator, e = y - r; K within 1e-6 of the error-system K* of the validation model, and the
    exported controller tracks the true inverter."""
    import yaml
    from torch_msql.run import fit
    log = _inverter_log(tmp_path / "log.csv", 400)
    cfg = {"name": "fitservo", "cost": {"Q": 0.1, "R": 1e-3, "gamma": 1.0, "formulation": "servo"},
           "learner": {"method": method, "max_iterations": 300, "tol": 1e-12},
           "validation": {"kind": "ups_inverter"},
           "logging": {"tensorboard": False, "figures": method == "identify"}}    # fit draws it too
    path = tmp_path / "fit.yaml"
    path.write_text(yaml.safe_dump(cfg))
    run_dir = tmp_path / "run"
    assert fit.main(["--config", str(path), "--data", str(log), "--out", str(run_dir)]) == 0
    result = json.loads((run_dir / "result.json").read_text())
    assert result["status"] == ["ok"] and result["formulation"] == "servo"
    assert _relative_K_error(result) <= 1e-6
    export_npz(run_dir, tmp_path / "c.npz")
    Ac, Bc, C = _inverter()
    A, B = _zoh(Ac, Bc, 1e-4)
    F, w0, Cr = _reference({"kind": "sinusoid", "freq_hz": 50.0, "amplitude": 1.0}, 1e-4)
    assert closed_loop_ratio(tmp_path / "c.npz", A, B, np.asarray(C), F, w0, Cr, 4000, 2000) <= 1e-9
    assert (run_dir / "tracking.png").is_file() == (method == "identify")


@pytest.mark.slow
def test_train_draws_the_tracking_figure(tmp_path):
    """tracking.png and .pdf in the run folder (y and r of the learned K and K*; fit: in the fit test), and the image in
    TensorBoard's events."""
    cfg = resolve_config(load_config(ROOT / "configs" / "servo.yaml"))
    cfg["logging"]["figures"] = True                 # off by default in the tests (conftest.py)
    run_experiment(cfg, root=tmp_path / "runs", echo=False)
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert (run_dir / "tracking.png").stat().st_size > 10_000 and (run_dir / "tracking.pdf").is_file()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    events = EventAccumulator(str(run_dir), size_guidance={"images": 0})
    events.Reload()
    assert "eval/tracking" in events.Tags()["images"]
