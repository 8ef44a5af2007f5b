"""``torch-msql export`` and ``controller_from_result``: a run's learned gain out of its folder.

The truth: the K that result.json holds, run through the window's definition written out with
plain index arithmetic (SPEC section 3: zp[k] = [u[k-1..k-N]; y[k-1..k-N]; w[k-N]], zero before
the start), against the exported matrices simulated sample by sample.
"""

import json
import math

import numpy as np
import pytest
import yaml

from torch_msql import cli
from torch_msql.run import train_command
from torch_msql.run.export import controller_from_result

QUIET = ["--set", "logging.tensorboard=false", "--set", "logging.progress=never", "--set", "evaluation.steps=50"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A MIMO run at three discounts (state_space: no period) and the paper's inverter at two
    loads (T = 1e-4)."""
    root = tmp_path_factory.mktemp("runs")
    made = {}
    for name, config, extra in (("mimo", "configs/mimo.yaml", ["--set", "cost.gamma=[0.5, 0.6, 0.7]"]),
                                ("paper", "configs/paper.yaml", ["--set", "plant.Ro=[40.0, 60.0]"])):
        code = train_command.main(["--config", config, "--run-dir", str(root / name), *QUIET, *extra])
        assert code == 0
        made[name] = root / name
    return made


def _window_policy(K: np.ndarray, N: int, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """u[k] = -K zp[k] for driving y (steps, p), w (steps, q), from an empty window."""
    u = np.zeros((len(y), K.shape[0]))
    past = lambda v, k, j: v[k - j] if k - j >= 0 else np.zeros(v.shape[1])  # noqa: E731
    for k in range(len(y)):
        zp = np.concatenate([past(u, k, j) for j in range(1, N + 1)] + [past(y, k, j) for j in range(1, N + 1)]
                            + [past(w, k, N)])
        u[k] = -K @ zp
    return u


def _simulate(npz, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    s, out = np.zeros(npz["A"].shape[0]), []
    for k in range(len(y)):
        v = np.concatenate([y[k], w[k]])
        out.append(npz["C"] @ s + npz["D"] @ v)
        s = npz["A"] @ s + npz["B"] @ v
    return np.array(out)


@pytest.mark.parametrize("name, episode, sizes, dt", [("mimo", 2, (2, 2, 2), math.nan), ("paper", 1, (1, 1, 2), 1e-4)])
def test_npz_round_trip_against_the_k_in_result_json(tmp_path, capsys, runs, name, episode, sizes, dt):
    out = tmp_path / "ctrl.npz"
    code = cli.main(["export", "--run-dir", str(runs[name]), "--episode", str(episode), "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    K = np.array(json.loads((runs[name] / "result.json").read_text())["K"][episode])
    N = yaml.safe_load((runs[name] / "config.yaml").read_text())["learner"]["window"]
    m, p, q = sizes
    with np.load(out) as npz:                        # plain arrays: no pickle, no python-control
        assert npz["A"].shape == (N * (m + p + q),) * 2 and npz["B"].shape == (N * (m + p + q), p + q)
        assert list(npz["inputs"]) == [f"y[{i}]" for i in range(p)] + [f"w[{i}]" for i in range(q)]
        assert list(npz["outputs"]) == [f"u[{i}]" for i in range(m)] and int(npz["window"]) == N
        assert (math.isnan(npz["dt"]) and math.isnan(dt)) or float(npz["dt"]) == dt
        np.testing.assert_array_equal(npz["K"], K)
        rng = np.random.default_rng(3)
        y, w = rng.standard_normal((15, p)), rng.standard_normal((15, q))
        want = _window_policy(K, N, y, w)
        np.testing.assert_allclose(_simulate(npz, y, w), want, rtol=0, atol=1e-12 * np.abs(want).max())


def test_controller_from_result_is_the_same_statespace(tmp_path, runs):
    ct = pytest.importorskip("control")
    ctrl = controller_from_result(runs["paper"], episode=-1)           # the last of the two episodes
    assert isinstance(ctrl, ct.StateSpace) and ctrl.dt == 1e-4
    assert (ctrl.ninputs, ctrl.noutputs, ctrl.nstates) == (3, 1, 2 * (1 + 1 + 2))
    assert ctrl.input_labels == ["y[0]", "w[0]", "w[1]"] and ctrl.output_labels == ["u[0]"]
    cli.main(["export", "--run-dir", str(runs["paper"]), "--episode", "1", "--out", str(tmp_path / "c.npz")])
    with np.load(tmp_path / "c.npz") as npz:
        for M in "ABCD":
            np.testing.assert_array_equal(getattr(ctrl, M), npz[M])
    assert controller_from_result(runs["mimo"]).dt is True                # state_space: unspecified


def _one_line_error(capsys, argv) -> str:
    try:
        code = cli.main(["export", *argv])
    except SystemExit as exc:                    # argparse's usage error, as on a command line
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and err.startswith("error: "), err
    return err


def test_bad_run_dirs_exit_2_with_one_line(tmp_path, capsys, runs):
    out = str(tmp_path / "k.npz")
    assert "does not exist" in _one_line_error(capsys, ["--run-dir", str(tmp_path / "nope"), "--out", out])
    (tmp_path / "empty").mkdir()
    assert "no config.yaml" in _one_line_error(capsys, ["--run-dir", str(tmp_path / "empty"), "--out", out])
    stopped = tmp_path / "stopped"
    stopped.mkdir()
    (stopped / "config.yaml").write_text((runs["mimo"] / "config.yaml").read_text())
    (stopped / "result.json").write_text(json.dumps({"run_state": "interrupted", "K": None}))
    assert "no learned K" in _one_line_error(capsys, ["--run-dir", str(stopped), "--out", out])
    (stopped / "result.json").write_text(json.dumps({"run_state": "completed", "episodes": 16,
                                                     "tables": {"arrays": "arrays.npz"}}))    # a chunked sweep
    assert "keeps K in arrays.npz" in _one_line_error(capsys, ["--run-dir", str(stopped), "--out", out])
    (stopped / "result.json").write_text("{not json")
    assert "result.json cannot be read" in _one_line_error(capsys, ["--run-dir", str(stopped), "--out", out])
    assert "out of range" in _one_line_error(capsys, ["--run-dir", str(runs["paper"]), "--episode", "2",
                                                      "--out", out])
    assert "ending in .npz" in _one_line_error(capsys, ["--run-dir", str(runs["paper"]), "--out", out + ".txt"])
    assert not (tmp_path / "k.npz").exists()
    (tmp_path / "k.npz").write_text("keep")
    assert "never overwrites" in _one_line_error(capsys, ["--run-dir", str(runs["paper"]), "--out", out])
    assert (tmp_path / "k.npz").read_text() == "keep"
    assert "required" in _one_line_error(capsys, ["--out", out])


def test_missing_python_control_is_one_line(monkeypatch, runs):
    import sys

    from torch_msql.errors import MsqlInputError
    from torch_msql.extras import INSTALL_HINT
    monkeypatch.setitem(sys.modules, "control", None)
    with pytest.raises(MsqlInputError) as info:
        controller_from_result(runs["paper"])
    assert str(info.value) == INSTALL_HINT


def test_public_api_names():
    import torch

    import torch_msql as tm
    assert tm.controller_from_result is controller_from_result
    assert {"Plant", "BlackBoxPlant", "LinearSimulator", "controller_from_result"} <= set(tm.__all__)
    sim = tm.LinearSimulator(tm.LinearPlant.ups_inverter(Ro=[40.0, 60.0]))
    assert isinstance(sim, tm.Plant)
    wrapped = tm.BlackBoxPlant(sim)
    assert wrapped.batch == 2 and torch.equal(wrapped.reset(), torch.zeros(2, 1))
