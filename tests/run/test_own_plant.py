"""Bring your own plant: Gymnasium envs and Python factories through the config, learned on one
trajectory each and compared with the truth computed from the matrices hidden inside them."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from torch_msql.errors import MsqlInputError
from torch_msql.run import train_command as train
from torch_msql.run.build import build_learner, build_problem
from torch_msql.run.config import apply_overrides, resolve_config
from torch_msql.system.riccati import ground_truth
from torch_msql.system.plant import LinearPlant
from torch_msql.system.exosystem import Exosystem

gym = pytest.importorskip("gymnasium")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "system"))
from hidden_plants import matrices  # noqa: E402
from conftest import scipy_window_gain  # noqa: E402

GAMMA, T = 0.2, 1e-3


def _config(plant: dict, seeds, schedule="bursts", validation=True, **learner) -> dict:
    cfg = {"name": "own", "plant": plant, "reference": {"kind": "sinusoid", "T": T}, "cost": {"gamma": GAMMA},
           "learner": {"samples": 30, **learner, "exploration": {"schedule": schedule, "lead": 4, "scale": 0.5}},
           "evaluation": {"steps": 200}, "logging": {"tensorboard": False}}
    if validation:
        A, B, C = zip(*(matrices(s) for s in seeds))
        cfg["validation"] = {"kind": "state_space", **{k: [M.tolist() for M in Ms] for k, Ms in zip("ABC", (A, B, C))}}
    return resolve_config(cfg)


def _gym(seeds) -> dict:
    return {"kind": "gymnasium", "env": "hidden_plants:HiddenLinearEnv", "kwargs": [{"seed": s} for s in seeds]}


def _python(seeds, **kw) -> dict:
    return {"kind": "python", "target": "hidden_plants:make_batch", "kwargs": {"seeds": list(seeds), **kw}}


def _truth_K(seeds):
    """K* from the hidden matrices by the project's Riccati solver, independent of the run."""
    A, B, C = (np.stack(M) for M in zip(*(matrices(s) for s in seeds)))
    plant = LinearPlant(*(torch.tensor(M, dtype=torch.float64) for M in (A, B, C)))
    exo = Exosystem.sinusoid(50.0, 1.0, 0.0, T)
    g = torch.full((len(seeds),), GAMMA, dtype=torch.float64)
    eye = lambda v, k: v * torch.eye(k, dtype=torch.float64).expand(len(seeds), k, k)  # noqa: E731
    return ground_truth(plant.A, plant.B, plant.C, exo.F.expand(len(seeds), 2, 2), exo.Cr.expand(len(seeds), 1, 2),
                        eye(0.1, 1), eye(0.001, 1), g, 2).K.numpy()


def _relative_K_error(result, seeds):
    K, K_star = np.array(result["K"]), _truth_K(seeds)
    return np.abs(K - K_star).reshape(len(seeds), -1).max(-1) / np.abs(K_star).reshape(len(seeds), -1).max(-1)


def _run(cfg, tmp_path):
    return train.run_experiment(cfg, tmp_path / "run", echo=False)


@pytest.mark.slow
def test_gym_env_learned_by_bursts_to_the_hidden_truth(tmp_path):
    seeds = [11]
    result = _run(_config(_gym(seeds), seeds), tmp_path)
    assert result["status"] == ["ok"] and result["truth"] == "validation"
    assert _relative_K_error(result, seeds).max() < 1e-6
    assert np.allclose(result["K_star"], _truth_K(seeds), rtol=1e-12, atol=0)


@pytest.mark.slow
def test_eight_gym_envs_with_different_matrices_are_eight_episodes(tmp_path):
    seeds = list(range(10, 18))
    result = _run(_config(_gym(seeds), seeds), tmp_path)
    assert result["episodes"] == 8 and result["status"] == ["ok"] * 8
    assert _relative_K_error(result, seeds).max() < 1e-6


@pytest.mark.slow
def test_python_factory_learned_by_bursts(tmp_path):
    seeds = [12, 13]
    result = _run(_config(_python(seeds), seeds), tmp_path)
    assert result["status"] == ["ok", "ok"]
    assert _relative_K_error(result, seeds).max() < 1e-6


@pytest.mark.slow
def test_window_start_with_save_restore_learns_the_truth(tmp_path):
    seeds = [12, 13]
    result = _run(_config(_python(seeds), seeds, schedule="window_start"), tmp_path)
    assert result["status"] == ["ok", "ok"]
    assert _relative_K_error(result, seeds).max() < 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("method, schedule, extra", [("identify", "bursts", {}), ("hybrid", "bursts", {}),
                                                     ("value_iteration", "every_step", {"beta": 0.0})])
def test_other_methods_and_every_step_on_a_python_plant(tmp_path, method, schedule, extra):
    result = _run(_config(_python([12]), [12], schedule=schedule, method=method, **extra), tmp_path)
    assert result["status"] == ["ok"]
    assert _relative_K_error(result, [12]).max() < 1e-6


@pytest.mark.parametrize("plant", [_gym([11]), _python([12], branchable=False)], ids=["gymnasium", "python"])
def test_window_start_without_save_restore_exits_2_writing_nothing(tmp_path, capsys, plant):
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(_config(plant, [11], schedule="window_start")))
    assert train.main(["--config", str(path), "--run-dir", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "learner.exploration.schedule" in err and "save() and restore()" in err and "bursts" in err
    assert "every_step" in err
    assert not (tmp_path / "run").exists()


def test_without_a_model_the_truth_is_null_and_the_summary_says_so(tmp_path, capsys):
    cfg = _config(_python([12]), [12], validation=False, max_iterations=2)
    result = train.run_experiment(cfg, tmp_path / "run")
    for key in ("H_star", "K_star", "H_error", "K_error", "riccati_residual", "truth"):
        assert result[key] is None, key
    assert result["closed_loop_radius"] == {"learned": None, "optimal": None}
    assert result["evaluation"]["tracking_rms_star"] is None
    assert np.isfinite(result["evaluation"]["tracking_rms"]).all()     # K on the plant, from reset()
    assert all(r["K_error"] is None for r in result["history"])
    saved = json.loads((tmp_path / "run" / "result.json").read_text())
    assert saved["K_star"] is None and saved["truth"] is None
    assert "no model, no K*" in capsys.readouterr().out


def test_missing_gymnasium_is_one_line_naming_the_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "gymnasium", None)           # import gymnasium -> ImportError
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(_config(_gym([11]), [11])))
    assert train.main(["--config", str(path), "--run-dir", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and 'pip install -e ".[gym]"' in err
    assert not (tmp_path / "run").exists()


BASE = _config(_python([12]), [12])


@pytest.mark.parametrize("overrides, message", [
    (["plant.kind=simulink"], "plant.kind: 'simulink' is not one of"),
    (["plant.target=hidden_plants.make_batch"], "plant.target: expected 'module:name'"),
    (["plant.target=no_such_module_xyz:make"], "plant.target: cannot import module 'no_such_module_xyz'"),
    (["plant.target=hidden_plants:nothing"], "plant.target: module 'hidden_plants' has no attribute 'nothing'"),
    (["plant.target=hidden_plants:broken_factory"], "plant.target: building the plant failed: RuntimeError: "
                                                    "the simulator license expired"),
    (["plant.target=hidden_plants:matrices", "plant.kwargs={seed: 1}"],
     "plant.target: 'hidden_plants:matrices' returned a tuple without batch"),
    (["plant.kwargs=[1, 2]"], "plant.kwargs: expected a mapping of keyword arguments"),
    (["validation.C=[[1.0, 0.0], [0.0, 1.0]]"], "validation: the model has m = 1 inputs and p = 2 outputs"),
    (["learner.method=bptt"], "learner.method: bptt needs a plant it can simulate"),
    (["noise.process=0.1"], "noise.process: the learner cannot disturb the state"),
])
def test_bad_plant_configs_are_one_clear_error(overrides, message):
    with pytest.raises(MsqlInputError, match=r"^" + __import__("re").escape(message.split(":")[0])) as info:
        cfg = apply_overrides(BASE, overrides)
        problem = build_problem(cfg)
        build_learner(cfg, problem)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_unknown_gymnasium_id_is_one_clear_error():
    with pytest.raises(MsqlInputError, match="plant.env: 'NoSuchEnv-v9' is neither 'module:Class' nor a registered"):
        build_problem(apply_overrides(_config(_gym([11]), [11]), ["plant.env=NoSuchEnv-v9", "plant.kwargs={}"]))


def test_validation_is_refused_for_a_plant_with_a_model():
    cfg = apply_overrides(BASE, {"plant": {"kind": "state_space", "A": [[0.5]], "B": [[1.0]], "C": [[1.0]]}})
    with pytest.raises(MsqlInputError, match="validation: only for a plant without a model"):
        build_problem(cfg)


def test_wrong_output_shape_from_step_writes_nothing(tmp_path):
    cfg = apply_overrides(BASE, ["plant.kwargs={seeds: [12], bad_shape: true}"])
    with pytest.raises(MsqlInputError, match=r"plant.target: step\(\) returned shape \(1, 0\)"):
        train.run_experiment(cfg, tmp_path / "run", echo=False)
    assert not (tmp_path / "run").exists()


def test_the_worked_example_builds(monkeypatch):
    """examples/saturating_inverter.py: three envs (one per bus voltage) and the linear inverter as
    validation; inside the limits the env is that linear plant, step for step."""
    examples = Path(__file__).resolve().parents[2] / "examples"
    monkeypatch.syspath_prepend(str(examples))
    import saturating_inverter as ex
    problem = build_problem(resolve_config(ex.CONFIG))
    assert problem.batch == len(ex.BUS) and problem.validation is not None
    env, model = ex.SaturatingInverterEnv(v_dc=1e9), LinearPlant.ups_inverter()
    env.reset(seed=0)
    x = torch.zeros(1, 2, dtype=torch.float64)
    for u in (100.0, -50.0, 20.0):
        y, *_ = env.step(np.array([u]))
        x = model(x, torch.tensor([[u]], dtype=torch.float64))
        assert abs(y[0] - float(model.output(x))) <= 1e-9 * abs(y[0])


def _inverter_K_star(gamma: float, window: int) -> np.ndarray:
    """K* of the linear inverter inside the limits, by scipy's DARE (:func:`conftest.scipy_window_gain`:
    independent of the run and of the project's Riccati code), in the window's zp."""
    return scipy_window_gain(LinearPlant.ups_inverter(), Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4), 0.1, 0.001, gamma,
                             window)[1]


@pytest.mark.parametrize("learner", [
    ["learner.max_iterations=12"],
    pytest.param(["learner.method=value_iteration", "learner.beta=0"], marks=pytest.mark.slow)],
    ids=["policy_iteration", "one_step_value_iteration"])
def test_the_worked_example_learns_k_star_behind_the_bus_limits(tmp_path, monkeypatch, learner):
    """examples/saturating_inverter.py at 320 V (grazed by the transients) and 280 V (clipped at
    every peak of the 311 V reference): the env's action space is the bus, the clipped command is
    recorded as the applied input, and the one-step rows are exact for the linear inverter, so
    policy iteration and one-step value iteration reach the linearization's K* (1e-6 relative:
    a few orders above the 1e-10 they reach, far below the 0.69 of recording the command)."""
    examples = Path(__file__).resolve().parents[2] / "examples"
    monkeypatch.syspath_prepend(str(examples))
    import saturating_inverter as ex
    cfg = apply_overrides(ex.CONFIG, ["plant.kwargs=[{v_dc: 320.0}, {v_dc: 280.0}]", "evaluation.steps=400",
                                      *learner])
    result = train.run_experiment(cfg, tmp_path / "run", echo=False)
    K, K_star = np.array(result["K"]), _inverter_K_star(0.5, 2)
    rel = np.abs(K - K_star).reshape(2, -1).max(-1) / np.abs(K_star).max()
    assert result["status"] == ["ok", "ok"]
    assert rel.max() < 1e-6, rel


def test_resume_is_refused_for_a_plant_that_keeps_its_state(tmp_path):
    (tmp_path / "old").mkdir()
    with pytest.raises(MsqlInputError, match="resume: a plant of kind python keeps its state to itself"):
        train.run_experiment(BASE, tmp_path / "old", resume=True, echo=False)
    assert list((tmp_path / "old").iterdir()) == []


def test_a_vector_env_a_registered_id_and_a_list_of_envs_step_alike():
    """The three ways to give B envs (a factory returning a VectorEnv, a registered id with
    num_envs, a 'module:Class' with one kwargs mapping per env) are the same plant."""
    from torch_msql.system.gym_plant import build_gym_plant
    if "HiddenLinear-v0" not in gym.registry:
        gym.register("HiddenLinear-v0", entry_point="hidden_plants:HiddenLinearEnv")
    like = dict(dtype=torch.float64, device="cpu")
    plants = [build_gym_plant("hidden_plants:make_vector", {"seeds": [3, 3]}, None, 0, **like),
              build_gym_plant("HiddenLinear-v0", {"seed": 3}, 2, 0, **like),
              build_gym_plant("hidden_plants:HiddenLinearEnv", [{"seed": 3}, {"seed": 3}], None, 0, **like)]
    u = torch.tensor([[1.0], [-2.0]], dtype=torch.float64)
    outputs = []
    for plant in plants:
        assert (plant.batch, plant.ninputs, plant.noutputs) == (2, 1, 1)
        plant.reset()
        outputs.append(torch.stack([plant.step(u * k)[0] for k in range(1, 5)]))
    A, B, C = matrices(3)
    x, expected = np.zeros(2), []
    for k in range(1, 5):
        x = A @ x + B[:, 0] * k
        expected.append(C @ x)
    for out in outputs:
        assert torch.allclose(out[:, 0], torch.tensor(np.array(expected)), rtol=1e-12, atol=0)
        assert torch.allclose(out[:, 1], -2 * out[:, 0], rtol=1e-12, atol=0)


def test_num_envs_contradicting_a_kwargs_list_is_refused():
    with pytest.raises(MsqlInputError, match="plant.num_envs: 3 but plant.kwargs lists 2 mappings"):
        build_problem(apply_overrides(_config(_gym([1, 2]), [1, 2]), ["plant.num_envs=3"]))


@pytest.mark.slow
def test_measurement_noise_reaches_the_learner_but_not_the_evaluation(tmp_path):
    """noise.measurement acts on the measured y of a black-box plant as on a model plant: the
    learned gain moves off the noise-free one; the (noise-free) evaluation still runs."""
    clean = _run(_config(_python([12]), [12], max_iterations=3), tmp_path / "a")
    noisy = _run(apply_overrides(_config(_python([12]), [12], max_iterations=3), ["noise.measurement=0.01"]),
                 tmp_path / "b")
    assert np.abs(np.array(noisy["K"]) - np.array(clean["K"])).max() > 1e-8
    assert np.isfinite(noisy["evaluation"]["tracking_rms"]).all()


def test_chunks_of_a_plant_without_a_model_are_refused_before_anything_is_written(tmp_path):
    from torch_msql.run.sharded import ScaleOut, run_sharded
    pytest.importorskip("pyarrow")
    with pytest.raises(MsqlInputError, match="--devices/--chunk-size: the plant .* cannot be cut"):
        run_sharded(BASE, tmp_path / "run", scale=ScaleOut(chunk_size=8), echo=False)
    assert not (tmp_path / "run").exists()
