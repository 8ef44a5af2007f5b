"""``tm.learn`` and ``tm.Result``: the README's script, the command line's fields and errors."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

import torch_msql as tm
from torch_msql.errors import ConfigError, MsqlInputError
from torch_msql.run.build import build_problem
from torch_msql.run.config import apply_overrides, resolve_config
from torch_msql.run.experiment import run_experiment
from torch_msql.run.result import TIMING_FIELDS
from torch_msql.system.tracking import LQT_TRACKS

from conftest import scipy_window_gain

ROOT = Path(__file__).resolve().parents[2]
A, B, C = [[1.1, 0.3], [-0.2, 0.8]], [[0.0], [1.0]], [[1.0, 0.0]]
CONFIG = {"name": "learn", "plant": {"kind": "state_space", "A": A, "B": B, "C": C},
          "reference": {"kind": "sinusoid", "freq_hz": 0.05, "T": 1.0},
          "cost": {"Q": 1.0, "R": 0.1, "gamma": 0.9}, "logging": {"tensorboard": False}}


def _readme_script(page: str = "README.md") -> str:
    text = (ROOT / page).read_text(encoding="utf-8")
    block = re.search(r"<!-- learn-example:start -->\n```python\n(.*?)```\n<!-- learn-example:end -->", text, re.S)
    assert block, f"{page} lost its learn-example block"
    return block.group(1)


def test_the_docs_show_the_readme_script_as_it_is():
    assert _readme_script("docs/index.md") == _readme_script("docs/guide/python-api.md") == _readme_script()


def _scipy_gain(gamma: float, window: int):
    """K* of the README's plant by scipy (:func:`conftest.scipy_window_gain`)."""
    return scipy_window_gain(tm.LinearPlant(A, B, C), tm.Exosystem.sinusoid(0.05, 1.0, 0.0, 1.0), 1.0, 0.1, gamma,
                             window)


def test_the_readme_script_reaches_k_star_and_its_controller_acts_as_k_star_on_the_plant(capsys):
    """The README block, run as written: status ok, K within 1e-6 (relative) of scipy's K*; then
    the exported controller, closed around the true plant in plain numpy, gives u[k] = -K*_X X[k]
    once its window holds the trajectory (Lemma 1), to within ||K - K*|| ||s[k]|| and rounding,
    and its y follows r."""
    namespace: dict = {}
    exec(compile(_readme_script(), "README.md", "exec"), namespace)
    result, controller = namespace["result"], namespace["controller"]
    window = namespace["problem"].window
    assert window == 2                         # the observability index of (A, C)
    K_X, K_star, Tm, B1 = _scipy_gain(0.9, window)
    rel = np.abs(result.K[0] - K_star).max() / np.abs(K_star).max()
    assert result.status == [tm.Status.OK] and rel < 1e-6, (result.status, rel)
    assert result.K_rel_error[0] == pytest.approx(rel, rel=1e-6, abs=1e-15)   # its own truth agrees
    assert "ok" in capsys.readouterr().out.lower()

    Ac, Bc, Cc = (np.asarray(M) for M in (controller.A, controller.B, controller.C))
    dK = np.linalg.norm(result.K[0] - K_star, 2)
    X, s = np.zeros(4), np.zeros(Ac.shape[0])
    X[2:] = [0.0, 1.0]                        # w0 of the unit sinusoid: r = sin
    Cr = tm.Exosystem.sinusoid(0.05, 1.0, 0.0, 1.0).Cr[0].numpy()
    worst, errors, refs = 0.0, [], []
    for k in range(200):
        y, w = (np.hstack([np.array(C, dtype=float), np.zeros((1, 2))]) @ X), X[2:]
        if k >= 100:                           # five periods of r after the transient
            errors.append(y - Cr @ w), refs.append(Cr @ w)
        u = Cc @ s                             # D = 0: u[k] from the window of past samples
        s = Ac @ s + Bc @ np.concatenate([y, w])
        if k >= window:                        # the window now holds the trajectory
            bound = dK * np.linalg.norm(s) + 1e-9 * (1 + np.abs(u).max())
            worst = max(worst, float(np.abs(u + K_X @ X).max() / bound))
        X = Tm @ X + B1 @ u
    assert worst <= 1.0, worst
    # and y follows r: the steady-state RMS(e)/RMS(r) below the project's "tracks" bound (LQT_TRACKS)
    ratio = float(np.sqrt(np.mean(np.square(errors)) / np.mean(np.square(refs))))
    assert ratio < LQT_TRACKS, ratio


def test_learn_gives_the_fields_train_writes_key_by_key(tmp_path):
    """One builder: learn() on the problem a config builds and train on that config agree in
    every field but the timings and train's validation check."""
    config = resolve_config(CONFIG)
    written = run_experiment(config, tmp_path / "run", echo=False)
    problem = build_problem(resolve_config(CONFIG))
    result = tm.learn(problem, seed=config["seed"])
    fields = result.to_json()
    assert set(fields) == set(written) - {*TIMING_FIELDS, "validation_check"} | {"learn_time_s"}
    for key in fields:
        if key not in TIMING_FIELDS:
            assert json.dumps(fields[key]) == json.dumps(written[key]), key
    loaded = tm.Result.load(tmp_path / "run")
    assert np.array_equal(loaded.K, result.K) and loaded.status == result.status
    np.testing.assert_array_equal(loaded.controller_matrices().A, result.controller_matrices().A)


def test_settings_are_checked_as_the_config_checks_them():
    problem = build_problem(resolve_config(CONFIG))
    with pytest.raises(ConfigError, match="did you mean 'beta'"):
        tm.learn(problem, bta=0)
    for key, value in (("beta", -1.0), ("signal", "pink"), ("max_iterations", "ten")):
        with pytest.raises(ConfigError) as config_error:
            section = "learner.exploration" if key == "signal" else "learner"
            resolve_config(apply_overrides(CONFIG, {f"{section}.{key}": value}))
        with pytest.raises(ConfigError) as learn_error:
            tm.learn(problem, **{key: value})
        assert str(learn_error.value) == str(config_error.value)
    with pytest.raises(ConfigError) as config_error:
        build_problem(resolve_config(apply_overrides(CONFIG, {"learner.samples": 5})))
    with pytest.raises(ConfigError, match="learner.samples: 5 rows cannot determine the 28 unknowns") as learn_error:
        tm.learn(problem, samples=5)
    assert str(learn_error.value) == str(config_error.value)
    with pytest.raises(ConfigError) as config_error:
        resolve_config(apply_overrides(CONFIG, {"learner.method": "value_iter"}))
    with pytest.raises(ConfigError, match="did you mean 'value_iteration'") as learn_error:
        tm.learn(problem, method="value_iter")
    assert str(learn_error.value) == str(config_error.value)


def test_the_window_and_dtype_mistakes_of_a_script_give_the_configs_messages():
    with pytest.raises(MsqlInputError) as config_error:
        build_problem(resolve_config(apply_overrides(CONFIG, {"learner.window": 1})))
    with pytest.raises(MsqlInputError) as api_error:
        tm.TrackingProblem(tm.LinearPlant(A, B, C), tm.Exosystem.sinusoid(0.05, 1.0, 0.0, 1.0), 1.0, 0.1, 0.9,
                           window=1)
    assert str(api_error.value) == str(config_error.value)
    # float32 matrices with the float64 reference compute in float64 and learn K*
    plant = tm.LinearPlant(torch.tensor(A), torch.tensor(B), torch.tensor(C))
    result = tm.learn(tm.TrackingProblem(plant, tm.Exosystem.sinusoid(0.05, 1.0, 0.0, 1.0), 1.0, 0.1, 0.9))
    assert result.status == [tm.Status.OK] and result.K_rel_error[0] < 1e-6


def test_a_plant_without_a_model_needs_its_window():
    sim = tm.BlackBoxPlant(tm.LinearSimulator(tm.LinearPlant(A, B, C)))
    with pytest.raises(MsqlInputError, match="window: a plant without a model needs the window given"):
        tm.TrackingProblem(sim, tm.Exosystem.sinusoid(0.05, 1.0, 0.0, 1.0), 1.0, 0.1, 0.9)


class _NoSave:
    """A plant of one's own with reset() and step() only (no save()/restore() to branch from)."""

    def __init__(self):
        self.inner = tm.LinearSimulator(tm.LinearPlant(A, B, C))
        self.batch, self.ninputs, self.noutputs = 1, 1, 1

    def reset(self):
        return self.inner.reset()

    def step(self, u):
        return self.inner.step(u)


def _black_box_problem():
    return tm.TrackingProblem(tm.BlackBoxPlant(_NoSave()), tm.Exosystem.sinusoid(0.05, 1.0, 0.0, 1.0), 1.0, 0.1,
                              0.9, window=2)


def test_what_train_refuses_before_running_learn_refuses_too():
    """The config's refusals that need the whole config (a method the servo formulation or a
    plant without a model cannot use, a schedule that needs save()/restore()) in the same words."""
    from torch_msql.system.servo import servo_problem
    servo = servo_problem(tm.LinearPlant(A, B, C), tm.Exosystem.sinusoid(0.05, 1.0, 0.0, 1.0), 1.0, 0.1, 0.9, 4)
    with pytest.raises(ConfigError, match="cost.formulation: servo is learned by value_iteration"):
        tm.learn(servo, "bptt")
    with pytest.raises(ConfigError, match="learner.method: bptt needs a plant it can simulate.*a plant without a "
                                          "model runs one trajectory"):
        tm.learn(_black_box_problem(), "bptt")
    with pytest.raises(ConfigError, match="learner.exploration.schedule: window_start branches every row"):
        tm.learn(_black_box_problem())


def test_a_plant_without_a_model_learns_with_no_truth_and_says_so():
    result = tm.learn(_black_box_problem(), schedule="bursts", max_iterations=3, samples=40)
    assert result.truth is None and result.K_rel_error is None and result.fields["truth"] is None
    assert result.fields["K_star"] is None and result.K.shape == (1, 1, 6)


def test_the_controller_of_a_sampled_plant_has_its_period():
    plant = tm.LinearPlant.ups_inverter(Ro=[40.0, 60.0])
    problem = tm.TrackingProblem(plant, tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4), 0.1, 1e-3, 0.5, window=2)
    result = tm.learn(problem, max_iterations=3)
    assert result.controller(1).dt == pytest.approx(1e-4)
    with pytest.raises(MsqlInputError, match="neither its problem"):
        tm.Result(result.fields).controller()


# -- tm.run_config and tm.problem_from_config: a config from Python, as the command line runs it --
def test_run_config_is_the_train_command_from_python(tmp_path):
    """The config's K* (scipy's DARE, independent of the run) is reached, the Result is the run
    folder's (the same fields as result.json), and the overrides are the command line's --set."""
    result = tm.run_config(CONFIG, tmp_path / "run", overrides=["learner.max_iterations=40"])
    written = json.loads((tmp_path / "run" / "result.json").read_text())
    assert result.fields == written and written["status"] == ["ok"]
    problem = tm.problem_from_config(CONFIG)
    assert problem.batch == 1 and problem.window == 2      # (A, C) has observability index 2: C, CA
    K_star = scipy_window_gain(tm.LinearPlant(A, B, C), tm.Exosystem.sinusoid(0.05, 1.0, 0.0, 1.0), 1.0, 0.1, 0.9,
                               problem.window)[1]
    assert np.abs(result.K - K_star).max() <= 1e-6 * np.abs(K_star).max()


def test_run_config_refused_leaves_no_folder(tmp_path):
    """A plant refused once the config resolves (window shorter than the observability index)
    gets the config's one-line error, and the run folder it would have made is not left."""
    with pytest.raises(MsqlInputError, match="learner.window"):
        tm.run_config(CONFIG, root=tmp_path / "new" / "runs", overrides={"learner.window": 1})
    assert list(tmp_path.iterdir()) == []                 # not even the root it would have made
    (tmp_path / "runs").mkdir()
    with pytest.raises(MsqlInputError, match="learner.window"):
        tm.run_config(CONFIG, root=tmp_path / "runs", overrides={"learner.window": 1})
    assert (tmp_path / "runs").is_dir() and not any((tmp_path / "runs").iterdir())   # a root that was there stays


def test_the_examples_use_the_public_api_only():
    """examples/ imports torch_msql's public names (and its figures), never the run.* internals."""
    for path in (ROOT / "examples").glob("*.py"):
        text = path.read_text(encoding="utf-8")
        assert not re.search(r"torch_msql\.(run|learning|system|baselines|studies)\b", text), path
