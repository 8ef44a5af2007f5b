"""The load step: detection by the Bellman residual, model-free re-learning, the new optimum."""

import pytest
import torch

import torch_msql as tm
from torch_msql.run.config import resolve_config
from torch_msql.errors import ConfigError
from torch_msql.run.online import LoadStep, after_config, run_online


def _config(steps=2600, step_at=1200, Ro_after=40.0, **learner):
    return resolve_config({
        "plant": {"kind": "ups_inverter"}, "cost": {"gamma": 0.009},
        "learner": {"max_iterations": 20, "exploration": {"schedule": "bursts", "lead": 4,
                                                          "signal": "gaussian", "scale": 0.009}, **learner},
        "online": {"plant_after": {"Ro": Ro_after}, "steps": steps, "step_at": step_at},
        "logging": {"tensorboard": False}})


def _truth(Ro):
    """K* of the inverter at this load, computed independently of the online run."""
    plant = tm.LinearPlant.ups_inverter(Ro=Ro)
    problem = tm.TrackingProblem(plant, tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4), 0.1, 1e-3, 0.009, 2)
    return problem.ground_truth()


@pytest.fixture(scope="module")
def load_step(tmp_path_factory):
    """One online run of the load step 50 -> 40 ohm, TensorBoard on: (run folder, result). With
    the keyed draws of seed 0 the re-learning ends at sample 3032 (1830 samples after the step)."""
    cfg = _config(steps=3400)
    cfg["logging"]["tensorboard"] = True
    run_dir = tmp_path_factory.mktemp("online") / "run"
    return run_dir, run_online(cfg, run_dir, echo=False)


@pytest.mark.slow
def test_load_step_is_detected_and_relearned_to_the_new_optimum(load_step):
    run_dir, result = load_step
    assert result["false_alarms"] == 0
    assert result["step_at"] <= result["detected_at"] <= result["step_at"] + 20
    assert result["recovered_at"] is not None and result["status"] == ["ok"]
    K = torch.tensor(result["K"], dtype=torch.float64).reshape(_truth(40.0).K.shape)
    assert (K - _truth(40.0).K).abs().max() <= 1e-6           # the bar
    assert (K - _truth(40.0).K).abs().max() < 1e-8            # what it reaches here
    assert (K - _truth(50.0).K).abs().max() > 1e-3            # it did move
    # what the relearned gain costs on the new plant: about K*'s (quadratic in a K error of 1e-8)
    assert result["closed_loop_stable_after"] == [True] and 0 <= result["excess_cost_after"][0] < 1e-10
    first = result["history"][0]["excess_cost_after"][0]       # the gain of plant 50 ohm on plant 40
    assert first is not None and first > result["excess_cost_after"][0]
    assert result["recovery_s"] == pytest.approx((result["recovered_at"] - result["step_at"]) * 1e-4)
    assert (run_dir / "online.png").is_file() and (run_dir / "result.json").is_file()
    # the one builder's fields too, judged on the plant after the step, and a completed run
    assert result["run_state"] == "completed" and result["K_star"] == result["K_star_after"]
    assert 0 < result["learn_time_s"] < result["wall_time_s"]       # the learning phases' steps only
    s = result["_series"]
    before = s["stat"][0, result["events"][0]["sample"] + 20:result["step_at"]]
    assert before.max() < 1e-3 * result["threshold"]          # the detector's margin before the step
    # the probing is off outside the learning phases
    assert s["probe"][0, result["recovered_at"]:].abs().max() == 0


@pytest.mark.slow
def test_no_change_no_alarm(tmp_path):
    result = run_online(_config(Ro_after=50.0), tmp_path / "run", echo=False)
    assert result["false_alarms"] == 0 and result["detected_at"] is None
    assert result["recovered_at"] is None


def test_load_step_switches_the_plant_at_the_sample():
    cfg = _config()
    from torch_msql.run.build import build_problem
    before, after = build_problem(cfg), build_problem(after_config(cfg))
    state = before.initial_state()
    u = torch.ones(1, 1, dtype=torch.float64)
    x = state.x.clone()
    with LoadStep(before, after, 3):
        for k in range(5):
            plant = before.plant if k < 3 else after.plant
            x = plant(x, u)
            state, _, _ = before.step(state, u)
            torch.testing.assert_close(state.x, x, rtol=0, atol=0)
    assert "step" not in vars(before)


@pytest.mark.parametrize("change, key", [
    ({"learner": {"exploration": {"schedule": "window_start"}}}, "learner.exploration.schedule"),
    ({"online": {"plant_after": None}}, "online.plant_after"),
    ({"online": {"plant_after": {"Rx": 40.0}}}, "online.plant_after: plant.Rx"),
    ({"online": {"step_at": 5000, "steps": 100}}, "online.step_at"),
    ({"learner": {"method": "identify"}}, "learner.method"),
])
def test_online_config_errors(tmp_path, change, key):
    cfg = _config()
    for section, values in change.items():
        for k, v in values.items():
            if isinstance(v, dict) and isinstance(cfg[section].get(k), dict) and k != "plant_after":
                cfg[section][k].update(v)
            else:
                cfg[section][k] = v
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        run_online(cfg, tmp_path / "run", echo=False)
    assert not (tmp_path / "run").exists()                    # nothing written


@pytest.mark.slow
def test_result_keeps_the_gain_shapes_and_tensorboard_gets_scalars(load_step):
    """K, K_star_before, K_star_after keep (batch, m, nzp) as train's result.json does; the
    TensorBoard log has the detector statistic and the K errors, grouped by phase."""
    import json

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir, _ = load_step
    saved = json.loads((run_dir / "result.json").read_text())
    after, before = _truth(40.0), _truth(50.0)
    for key, truth in (("K", after), ("K_star_after", after), ("K_star_before", before)):
        K = torch.tensor(saved[key], dtype=torch.float64)
        assert K.shape == truth.K.shape == (1, 1, 6), key
        assert (K - truth.K).abs().max() <= 1e-6, key
    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"learn/dH_max", "learn/K_error_before_max", "learn/K_error_after_max", "learn/N_j",
            "run/detector_statistic_max", "error/K_before_max", "error/K_after_max"} <= tags
    stat = {e.step: e.value for e in acc.Scalars("run/detector_statistic_max")}
    assert max(stat.values()) > saved["threshold"]                     # the step was seen
    assert max(v for k, v in stat.items() if k < saved["step_at"]) < saved["threshold"]
    err_after = acc.Scalars("error/K_after_max")
    assert err_after[-1].value <= 1e-6 < err_after[0].value               # re-learned to K*(after)
