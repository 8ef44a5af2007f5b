"""``torch-msql fit``: learning from a recorded log, checked against a Riccati K* computed here.

The logs are simulated in numpy (white-noise input into configs/mimo.yaml's plant, 2 inputs and
2 outputs); the truth is scipy's discounted DARE on the augmented system, mapped to the window
by a least-squares fit of the simulated states X[k] = [x[k]; w[k]] on zp[k] (Lemma 1 says the
map is exact, and the fit does not use the package's reconstruction formula).
"""

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sl
import yaml

from torch_msql import cli
from torch_msql.run import fit

A = np.array([[0.9, 0.3, 0.0, 0.1], [-0.3, 0.9, 0.1, 0.0], [0.0, 0.0, 0.8, 0.4], [0.05, 0.0, -0.4, 0.8]])
B = np.array([[1.0, 0.0], [0.0, 0.5], [0.3, 1.0], [0.0, 0.2]])
C = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
F = np.array([[0.998026728428272, 0.0627905195293134], [-0.0627905195293134, 0.998026728428272]])
CR = np.eye(2)
Q, R, GAMMA, N = np.diag([1.0, 2.0]), 0.1 * np.eye(2), 0.7, 2
T = 200                     # samples per episode: 198 rows for the 78 unknowns (l = 12)
COLUMNS = ["u1", "u2", "y1", "y2", "r1", "r2", "w1", "w2"]
COST = {"Q": Q.tolist(), "R": R.tolist(), "gamma": GAMMA}
PLANT = {"kind": "state_space", "A": A.tolist(), "B": B.tolist(), "C": C.tolist()}
REFERENCE = {"kind": "exosystem", "F": F.tolist(), "w0": [0.0, 1.0], "Cr": CR.tolist()}
# Value iteration on the same rows converges like gamma^j; K within 1e-6 relative is far above
# the rounding that 198 well-excited rows leave (the run's own tol is 1e-12).
K_RTOL = 1e-6


def simulate(seed: int, samples: int = T, inputs=lambda rng: rng.standard_normal(2)):
    """One log ``(samples, 8)`` in COLUMNS order and the states ``X (samples, 6)``;
    ``inputs(rng)``: u[k] (default white noise)."""
    rng = np.random.default_rng(seed)
    x, w = rng.standard_normal(4), np.array([0.0, 1.0])
    rows, states = [], []
    for _ in range(samples):
        u = inputs(rng)
        rows.append([*u, *(C @ x), *(CR @ w), *w])
        states.append([*x, *w])
        x, w = A @ x + B @ u, F @ w
    return np.array(rows), np.array(states)


def riccati_K(log: np.ndarray, states: np.ndarray) -> np.ndarray:
    """K* (2, 10) on zp = [u(k-1); u(k-2); y(k-1); y(k-2); w(k-2)]."""
    Tm, B1 = sl.block_diag(A, F), np.vstack([B, np.zeros((2, 2))])
    C1 = np.hstack([C, -CR])
    P = sl.solve_discrete_are(np.sqrt(GAMMA) * Tm, np.sqrt(GAMMA) * B1, C1.T @ Q @ C1, R)
    K_X = np.linalg.solve(R + GAMMA * B1.T @ P @ B1, GAMMA * B1.T @ P @ Tm)
    u, y, w = log[:, 0:2], log[:, 2:4], log[:, 6:8]
    k = np.arange(N, len(log))
    zp = np.hstack([u[k - 1], u[k - 2], y[k - 1], y[k - 2], w[k - 2]])
    M = np.linalg.lstsq(zp, states[k], rcond=None)[0].T              # X[k] = M zp[k]
    return K_X @ M


def write_csv(path, log, episodes=None):
    with open(path, "w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(COLUMNS + (["episode"] if episodes is not None else []))
        for i, row in enumerate(log):
            out.writerow([repr(float(v)) for v in row] + ([episodes[i]] if episodes is not None else []))
    return path


def write_config(tmp_path, name="cfg.yaml", **sections):
    cfg = {"name": "fit", "cost": COST, "learner": {"window": N, "max_iterations": 200, "tol": 1e-12},
           **sections}
    path = tmp_path / name
    path.write_text(yaml.safe_dump(cfg))
    return path


def run_fit(capsys, config, data, run_dir, *extra):
    code = fit.main(["--config", str(config), "--data", str(data), "--run-dir", str(run_dir), *extra])
    out = capsys.readouterr()
    return code, out


def _scalar_tags(run_dir) -> set:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return set(acc.Tags()["scalars"])


def result(run_dir):
    return json.loads((run_dir / "result.json").read_text())


def rel_error(K, K_star):
    return np.abs(np.array(K) - K_star).max() / np.abs(K_star).max()


@pytest.fixture(scope="module")
def recorded():
    log, states = simulate(seed=0)
    return log, riccati_K(log, states)


def test_csv_without_plant_recovers_the_riccati_gain(tmp_path, capsys, recorded):
    log, K_star = recorded
    data = write_csv(tmp_path / "log.csv", log)
    code, out = run_fit(capsys, write_config(tmp_path), data, tmp_path / "run")
    assert code == 0, out.err
    res = result(tmp_path / "run")
    assert res["status"] == ["ok"] and res["converged"] == [True]
    assert rel_error(res["K"][0], K_star) < K_RTOL
    assert res["H_star"] is None and res["K_star"] is None and res["K_error"] is None
    assert res["evaluation"] is None and res["schedule"] == "recorded"
    assert res["data"]["samples"] == T and res["data"]["rows"] == T - N and res["data"]["format"] == "csv"
    assert "no model" in out.out and "max|K - K*|" in out.out
    tags = _scalar_tags(tmp_path / "run")
    assert {"convergence/dH_max", "schedule/N_j", "data/rank_min"} <= tags and not any("error/" in t for t in tags)
    saved = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())
    assert saved["plant"] is None and saved["learner"]["beta"] == 0


def test_without_a_model_the_note_is_once_and_the_record_is_absolute(tmp_path, capsys, monkeypatch, recorded):
    """The summary's no-model note is printed once and says the plant came from a log (not
    reset/step); result.json keeps the data path absolute; config.yaml leaves out learner.samples
    (the rows are the log's)."""
    write_csv(tmp_path / "log.csv", recorded[0])
    monkeypatch.chdir(tmp_path)
    code, out = run_fit(capsys, write_config(tmp_path), "log.csv", tmp_path / "run")
    assert code == 0, out.err
    assert out.out.count("no model") == 1 and "reset/step" not in out.out
    assert "learned from a recorded log" in out.out
    assert result(tmp_path / "run")["data"]["path"] == str(tmp_path.resolve() / "log.csv")
    assert "samples" not in yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())["learner"]


def test_a_nan_sample_is_refused_with_advice_that_works(tmp_path, capsys, recorded):
    """Dropping the NaN sample (the old advice) leaves a gap that the w residual refuses; the
    unbroken stretch after it (the advice now) is learned from."""
    log = recorded[0]
    rows = _nan(log)
    path = tmp_path / "nan.csv"
    with open(path, "w", newline="") as fh:
        csv.writer(fh).writerows([COLUMNS, *rows])
    cfg = write_config(tmp_path)
    code, out = run_fit(capsys, cfg, path, tmp_path / "run")
    assert code == 2 and "unbroken stretch" in out.err and "drop or repair" not in out.err, out.err
    code, out = run_fit(capsys, cfg, write_csv(tmp_path / "dropped.csv", np.delete(log, 5, 0)), tmp_path / "run")
    assert code == 2 and "does not follow" in out.err, out.err
    code, out = run_fit(capsys, cfg, write_csv(tmp_path / "stretch.csv", log[6:]), tmp_path / "run")
    assert code == 0 and result(tmp_path / "run")["status"] == ["ok"], out.err


def test_config_plant_is_the_validation_truth(tmp_path, capsys, recorded):
    log, K_star = recorded
    data = write_csv(tmp_path / "log.csv", log)
    cfg = write_config(tmp_path, plant=PLANT, reference=REFERENCE, evaluation={"steps": 400})
    code, out = run_fit(capsys, cfg, data, tmp_path / "run")
    assert code == 0, out.err
    res = result(tmp_path / "run")
    assert rel_error(res["K_star"][0], K_star) < 1e-9        # the package's truth agrees with scipy's
    assert res["K_error"][0] < K_RTOL * np.abs(K_star).max()
    assert res["validation"] == {"plant": "config", "reference": "config"}
    assert {"error/K_max", "error/H_max", "eval/tracking_rms_max"} <= _scalar_tags(tmp_path / "run")
    # the excess cost on the validation model, as train reports it: K within 1e-6 of K* costs at
    # most about (1e-6)^2 relative (quadratic near K*), and the loop is stable
    assert 0.0 <= res["excess_cost"][0] < 1e-8 and res["closed_loop_stable"] == [True]
    assert "excess cost J(K)/J(K*)-1" in out.out
    assert res["evaluation"]["tracking_rms"][0] == pytest.approx(res["evaluation"]["tracking_rms_star"][0],
                                                                 rel=1e-6)


@pytest.mark.parametrize("method,extra", [("policy_iteration", {"initial_gain": np.zeros((2, 10)).tolist()}),
                                          ("identify", {})])
def test_policy_iteration_and_identify_from_the_log(tmp_path, capsys, recorded, method, extra):
    log, K_star = recorded                       # the plant is open-loop stable: K0 = 0 is admissible
    cfg = write_config(tmp_path, learner={"window": N, "method": method, "max_iterations": 50,
                                          "tol": 1e-12, **extra})
    code, out = run_fit(capsys, cfg, write_csv(tmp_path / "log.csv", log), tmp_path / "run")
    assert code == 0, out.err
    res = result(tmp_path / "run")
    assert res["method"] == method and res["status"] == ["ok"]
    assert rel_error(res["K"][0], K_star) < K_RTOL


def _npz_arrays(logs):
    """``{u, y, r, w}`` of one log ``(T, dim)`` or of several ``(episodes, T, dim)``."""
    cols = dict(zip("uyrw", (0, 2, 4, 6)))
    if len(logs) == 1:
        return {s: logs[0][:, i:i + 2] for s, i in cols.items()}
    return {s: np.stack([lg[:, i:i + 2] for lg in logs]) for s, i in cols.items()}


@pytest.mark.parametrize("seeds", [(1,), (1, 2)])
def test_npz_one_episode_and_episodes_first(tmp_path, capsys, seeds):
    logs = [simulate(seed) for seed in seeds]
    np.savez(tmp_path / "log.npz", **_npz_arrays([lg for lg, _ in logs]))
    code, out = run_fit(capsys, write_config(tmp_path), tmp_path / "log.npz", tmp_path / "run")
    assert code == 0, out.err
    res = result(tmp_path / "run")
    assert res["episodes"] == len(seeds) and res["data"]["format"] == "npz"
    for b, pair in enumerate(logs):
        assert rel_error(res["K"][b], riccati_K(*pair)) < K_RTOL


def test_csv_episode_column(tmp_path, capsys):
    logs = [simulate(seed) for seed in (3, 4)]
    data = write_csv(tmp_path / "log.csv", np.vstack([logs[0][0], logs[1][0]]), episodes=[7] * T + [9] * T)
    code, out = run_fit(capsys, write_config(tmp_path), data, tmp_path / "run")
    assert code == 0, out.err
    res = result(tmp_path / "run")
    assert res["episodes"] == 2 and res["data"]["episodes"] == [7, 9]
    for b, pair in enumerate(logs):
        assert rel_error(res["K"][b], riccati_K(*pair)) < K_RTOL


def test_parquet_round_trip(tmp_path, capsys, recorded):
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    log, K_star = recorded
    pq.write_table(pa.table({name: log[:, i] for i, name in enumerate(COLUMNS)}), tmp_path / "log.parquet")
    code, out = run_fit(capsys, write_config(tmp_path), tmp_path / "log.parquet", tmp_path / "run")
    assert code == 0, out.err
    res = result(tmp_path / "run")
    assert res["data"]["format"] == "parquet" and rel_error(res["K"][0], K_star) < K_RTOL


def test_parquet_without_pyarrow_names_the_extra(tmp_path, capsys, monkeypatch):
    (tmp_path / "log.parquet").write_bytes(b"PAR1")
    monkeypatch.setitem(sys.modules, "pyarrow", None)          # import pyarrow raises ImportError
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    code, out = run_fit(capsys, write_config(tmp_path), tmp_path / "log.parquet", tmp_path / "run")
    assert code == 2 and 'pip install -e ".[parquet]"' in out.err
    assert not (tmp_path / "run").exists()


def _text(log):
    return [[repr(float(v)) for v in row] for row in log]


def _nan(log):
    rows = _text(log)
    rows[5][3] = "nan"
    return rows


def _ragged(log):
    rows = _text(log)
    rows[7] = rows[7][:-1]
    return rows


def _constant_input(_):
    return _text(simulate(0, inputs=lambda rng: np.array([0.3, rng.standard_normal()]))[0])


def _two_level_input(_):
    """A PRBS-like input: u^2 is constant, so H's u(k)^2 and u(k-1)^2 entries cannot be told apart."""
    return _text(simulate(0, inputs=lambda rng: rng.choice([-1.0, 1.0], size=2) * [1.0, 0.5])[0])


BAD = {      # case: (rows from the white-noise log, what the one line must say)
    "nan": (_nan, "line 7, column y2 is NaN"),
    "ragged": (_ragged, "line 9 has 7 fields but the header has 8"),
    "too_short": (lambda log: _text(log[:60]), "fewer than the 78 unknowns"),
    "constant_input": (_constant_input, "u1(k) - u1(k-1) = 0"),
    "two_level_input": (_two_level_input, "the quadratic features of z determine"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_files_exit_2_with_one_line_and_nothing_written(tmp_path, capsys, monkeypatch, recorded, case):
    make, expected = BAD[case]
    path = tmp_path / f"{case}.csv"
    with open(path, "w", newline="") as fh:
        csv.writer(fh).writerows([COLUMNS, *make(recorded[0])])
    monkeypatch.chdir(tmp_path)                                  # a fresh runs/ would appear here
    cfg = write_config(tmp_path)
    for run_dir in (["--run-dir", str(tmp_path / "run")], []):
        code = fit.main(["--config", str(cfg), "--data", str(path), *run_dir])
        err = capsys.readouterr().err
        assert code == 2
        assert err.count("\n") == 1 and err.startswith("error: ") and expected in err, err
    assert not (tmp_path / "run").exists() and not (tmp_path / "runs").exists()


def test_more_bad_files(tmp_path, capsys, recorded):
    log = recorded[0]
    cfg = write_config(tmp_path)
    cases = {}
    np.savez(tmp_path / "short_y.npz", u=log[:, :2], y=log[:-1, 2:4], r=log[:, 4:6], w=log[:, 6:8])
    cases["short_y.npz"] = "disagree on episodes and samples"
    with open(tmp_path / "no_w.csv", "w", newline="") as fh:
        csv.writer(fh).writerows([COLUMNS[:6], *log[:, :6].tolist()])
    cases["no_w.csv"] = "no w column"
    write_csv(tmp_path / "unequal.csv", log[:150], episodes=[0] * 80 + [1] * 70)
    cases["unequal.csv"] = "need equal lengths"
    write_csv(tmp_path / "interleaved.csv", log[:4], episodes=[0, 1, 0, 1])
    cases["interleaved.csv"] = "must be consecutive"
    noisy = log.copy()
    noisy[:, 6] += 1e-3 * np.random.default_rng(9).standard_normal(len(log))
    write_csv(tmp_path / "noisy_w.csv", noisy)
    cases["noisy_w.csv"] = "the logged w does not follow w[k+1] = F w[k]"
    for name, expected in cases.items():
        code, out = run_fit(capsys, cfg, tmp_path / name, tmp_path / "run")
        assert code == 2 and out.err.count("\n") == 1 and expected in out.err, (name, out.err)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("how", ["config", "set"])
def test_multistep_beta_refused(tmp_path, capsys, recorded, how):
    data = write_csv(tmp_path / "log.csv", recorded[0])
    if how == "config":
        cfg, extra = write_config(tmp_path, learner={"window": N, "beta": 4.0}), []
    else:
        cfg, extra = write_config(tmp_path), ["--set", "learner.beta=1"]
    code, out = run_fit(capsys, cfg, data, tmp_path / "run", *extra)
    assert code == 2 and out.err.count("\n") == 1
    assert "learner.beta" in out.err and "off-policy" in out.err and "beta: 0" in out.err
    assert not (tmp_path / "run").exists()


def test_methods_that_need_a_simulator_refused(tmp_path, capsys, recorded):
    data = write_csv(tmp_path / "log.csv", recorded[0])
    code, out = run_fit(capsys, write_config(tmp_path, learner={"window": N, "method": "bptt"}), data,
                        tmp_path / "run")
    assert code == 2 and "learner.method: bptt" in out.err and not (tmp_path / "run").exists()


def test_existing_run_folder_is_never_overwritten(tmp_path, capsys, recorded):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "result.json").write_text("keep")
    code, out = run_fit(capsys, write_config(tmp_path), write_csv(tmp_path / "log.csv", recorded[0]), run_dir)
    assert code == 2 and "not empty" in out.err
    assert (run_dir / "result.json").read_text() == "keep"


def test_cli_subcommand(tmp_path, capsys, recorded):
    data = write_csv(tmp_path / "log.csv", recorded[0])
    code = cli.main(["fit", "--config", str(write_config(tmp_path)), "--data", str(data),
                     "--run-dir", str(tmp_path / "run"), "--set", "logging.tensorboard=false"])
    assert code == 0, capsys.readouterr().err
    assert rel_error(result(tmp_path / "run")["K"][0], recorded[1]) < K_RTOL


def test_validation_reference_from_the_log_or_refused_when_it_differs(tmp_path, capsys, recorded):
    log, K_star = recorded
    data = write_csv(tmp_path / "log.csv", log)
    code, out = run_fit(capsys, write_config(tmp_path, plant=PLANT, evaluation={"steps": 100}), data,
                        tmp_path / "run")
    assert code == 0, out.err
    res = result(tmp_path / "run")
    assert res["validation"]["reference"] == "log" and rel_error(res["K_star"][0], K_star) < 1e-9
    other = {**REFERENCE, "F": sl.expm(0.5 * sl.logm(F)).real.tolist()}       # half the frequency
    code, out = run_fit(capsys, write_config(tmp_path, plant=PLANT, reference=other), data, tmp_path / "run2")
    assert code == 2 and "reference: its F differs" in out.err and not (tmp_path / "run2").exists()


@pytest.mark.slow
def test_python_dash_m_entry_point(tmp_path, recorded):
    data = write_csv(tmp_path / "log.csv", recorded[0])
    proc = subprocess.run([sys.executable, "-m", "torch_msql.fit", "--config", str(write_config(tmp_path)),
                           "--data", str(data), "--run-dir", str(tmp_path / "run")],
                          cwd=Path(__file__).resolve().parents[2], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "no model" in proc.stdout and (tmp_path / "run" / "result.json").is_file()


def test_validation_section_is_the_truth_without_a_plant(tmp_path, capsys, recorded):
    """``validation:`` as in train: the model when the plant is absent or has none (a simulator of
    the user's, never built by fit: its target need not even import)."""
    log, K_star = recorded
    data = write_csv(tmp_path / "log.csv", log)
    validation = {**PLANT}
    for i, plant in enumerate([None, {"kind": "python", "target": "not_a_module_here:make_plant"}]):
        cfg = write_config(tmp_path, f"cfg{i}.yaml", validation=validation, evaluation={"steps": 100},
                           **({"plant": plant} if plant else {}))
        code, out = run_fit(capsys, cfg, data, tmp_path / f"run{i}")
        assert code == 0, out.err
        res = result(tmp_path / f"run{i}")
        assert res["truth"] == "validation" and res["validation"] == {"plant": "validation", "reference": "log"}
        assert rel_error(res["K_star"][0], K_star) < 1e-9                 # scipy's K* of those matrices
        assert res["K_error"][0] == pytest.approx(np.abs(np.array(res["K"][0]) - K_star).max(), rel=1e-6)
        assert res["K_error"][0] < K_RTOL * np.abs(K_star).max() and "no model" not in out.out


def test_validation_refused_next_to_a_model_or_of_other_sizes(tmp_path, capsys, recorded):
    data = write_csv(tmp_path / "log.csv", recorded[0])
    code, out = run_fit(capsys, write_config(tmp_path, plant=PLANT, validation=PLANT), data, tmp_path / "run")
    assert code == 2 and "validation: only for" in out.err and "its own truth" in out.err
    assert len(out.err.strip().splitlines()) == 1 and not (tmp_path / "run").exists()
    siso = {"kind": "state_space", "A": [[0.5]], "B": [[1.0]], "C": [[1.0]]}
    code, out = run_fit(capsys, write_config(tmp_path, validation=siso), data, tmp_path / "run")
    assert code == 2 and "validation: the validation model has m = 1" in out.err and not (tmp_path / "run").exists()


def test_export_of_a_fit_run_takes_its_sizes_from_the_log(tmp_path, capsys, recorded):
    """No plant or reference in the config: q from result.json's data sizes, no period."""
    from torch_msql.run.export import load_run_controller
    code, out = run_fit(capsys, write_config(tmp_path), write_csv(tmp_path / "log.csv", recorded[0]),
                        tmp_path / "run", "--set", "logging.tensorboard=false")
    assert code == 0, out.err
    c = load_run_controller(tmp_path / "run")
    assert (c.window, c.noutputs, c.nexo, c.dt) == (N, 2, 2, None)
    np.testing.assert_array_equal(c.K.numpy(), np.array(result(tmp_path / "run")["K"][0]))
    assert rel_error(c.K.numpy(), recorded[1]) < K_RTOL


def test_instrumental_variables_refused_on_a_log(tmp_path, capsys, recorded):
    """iv needs the behaviour's gain to read the probing off the data; a log has no such gain."""
    data = write_csv(tmp_path / "log.csv", recorded[0])
    code, out = run_fit(capsys, write_config(tmp_path), data, tmp_path / "run", "--set", "learner.estimator=iv")
    assert code == 2 and out.err.count("\n") == 1 and "learner.estimator: iv" in out.err
    assert not (tmp_path / "run").exists()


def test_value_iteration_on_a_log_never_holds_an_update(tmp_path, capsys, monkeypatch, recorded):
    """The same rows come back every iteration, so a held update would be held for good: the
    safety hold (and its refusal of a kernel whose H_uu is not positive definite) is off there."""
    from torch_msql.learning.rules import ValueIteration
    data = write_csv(tmp_path / "log.csv", recorded[0])
    seen, original = [], ValueIteration.judge

    def judge(self, learner, *args):
        seen.append(learner.restarts)
        return original(self, learner, *args)

    monkeypatch.setattr(ValueIteration, "judge", judge)
    code, _ = run_fit(capsys, write_config(tmp_path), data, tmp_path / "run")
    assert code == 0 and seen and not any(seen)
