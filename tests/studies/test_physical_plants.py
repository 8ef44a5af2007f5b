"""The physical plants of studies/physical_plants.py at default settings from K = 0 (issue 20).

Truth: the Riccati K* of each sampled model (``problem.ground_truth()``, scipy's DARE), and
its closed-loop radius read off the simulator. The gain error is relative, ``max|K - K*| /
max|K*|``, against the issue's bound 1e-6. Measured with benchmarks/physical_plants.py."""

import math

import pytest
import torch

from torch_msql.learning.features import kernel_to_theta, num_features
from torch_msql.learning.identifiability import difference_share, z_labels
from torch_msql.learning.monitor import EpisodeMonitor
from torch_msql.run.build import build_learner, build_problem
from torch_msql.studies import physical_plants
from torch_msql.system.evaluation import closed_loop_radius


def _learn(name, **overrides):
    """Learner and relative K error of plant ``name`` at default settings (plus ``overrides``)."""
    config = physical_plants.config(name, overrides)
    problem = build_problem(config)
    learner = build_learner(config, problem)
    while not learner.done:
        learner.step()
    K_star = problem.ground_truth().K
    return learner, float((learner.K - K_star).abs().max() / K_star.abs().max())


def test_every_plant_builds_at_default_settings_and_its_optimum_stabilizes():
    """Ten plants (at least), each a continuous model sampled by zero-order hold with its period,
    accepted by the config's checks at the defaults; K* solves the discounted ARE (its residual)
    and stabilizes the sampled plant (radius below 1: a learner runs its gains on the plant)."""
    assert len(physical_plants.PLANTS) >= 10
    for name, plant in physical_plants.PLANTS.items():
        assert plant.doc and plant.units, name
        config = physical_plants.config(name)
        assert config["plant"]["kind"] == "continuous" and config["plant"]["T"] == plant.T
        problem = build_problem(config)
        truth = problem.ground_truth()
        assert float(truth.residual.max()) < 1e-8, name            # relative: max|residual| / max|P|
        assert float(closed_loop_radius(problem, truth.K)[0]) < 1.0, name


def test_cruise_control_in_newtons_learns_k_star_at_default_settings():
    """The issue's example: the set point reached from rest grows the signals 10x and more, which
    the size test held for good (held_gain, K 0.41 off). The loop test adopts: ok within 1e-6."""
    learner, error = _learn("cruise_control")
    assert learner.status() == ["ok"], learner.status_details()[0]["message"]
    assert error < 1e-6
    assert learner.status_details()[0]["held"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["dc_motor_speed", "thermal", "servo_position", "mass_spring_damper",
                                  "two_tanks", "buck_converter"])
def test_value_iteration_learns_k_star_at_default_settings(name):
    """Measured before the loop test: held_gain on each of the first four (K 0.5 to 1.8 off).
    The two tanks and the buck converter ended not_converged while the reference's own block of
    H settled at gamma^N a step (K within 1e-6 long before); the stopping rule leaves it out and
    closes it (tests/learning/test_reference_block.py): ok in 32 and 8 iterations."""
    learner, error = _learn(name)
    assert learner.status() == ["ok"] and error < 1e-6, (learner.status_details()[0]["message"], error)


@pytest.mark.slow
@pytest.mark.parametrize("name", physical_plants.names())
def test_identify_then_design_learns_k_star_at_default_settings(name):
    """The baseline on the same data budget: every plant ok within 1e-6 (measured 5e-7 for the
    aircraft pitch, 3e-10 or better for the others; before the loop test half of them ended
    held_gain on the exact K*, whose transient from rest the size test took for growth)."""
    learner, error = _learn(name, **{"learner.method": "identify"})
    assert learner.status() == ["ok"] and error < 1e-6, (learner.status_details()[0]["message"], error)


@pytest.mark.slow
def test_not_converged_names_max_iterations_and_more_iterations_reach_k_star():
    """The two tanks (slow poles against T) stopped at 15 iterations: not_converged, naming
    learner.max_iterations; the default 50 end ok within 1e-6 (measured at 32)."""
    learner, _ = _learn("two_tanks", **{"learner.max_iterations": 15})
    assert learner.status() == ["not_converged"]
    assert "learner.max_iterations" in learner.status_details()[0]["message"]
    learner, error = _learn("two_tanks")
    assert learner.status() == ["ok"] and error < 1e-6, error


@pytest.mark.slow
def test_quarter_car_names_the_probing_scale_and_a_larger_one_reaches_k_star():
    """Forces of kN, travel in cm: ok, but a weakly excited direction may leave K off by more than
    1e-6, which the message says, naming learner.exploration.scale (the error itself is rounding
    along that direction: measured 2e-6 on one machine, 4e-7 on another); at 0.5 (ten times the
    default) K is within 1e-6 (measured 5e-8)."""
    learner, _ = _learn("quarter_car")
    message = learner.status_details()[0]["message"]
    assert "weakly excited" in message and "learner.exploration.scale" in message, message
    learner, error = _learn("quarter_car", **{"learner.exploration.scale": 0.5})
    assert learner.status() == ["ok"] and error < 1e-6, error


def _form(labels, weights):
    """The theta ``(f,)`` of the relation ``(sum_j weights[j] z_j)^2 = 0`` on the z named ``labels``."""
    n = torch.tensor([float(weights.get(lab, 0.0)) for lab in labels], dtype=torch.float64)
    return kernel_to_theta(torch.outer(n, n))


def test_the_fast_sampling_advice_needs_a_difference_of_output_samples_and_a_probing_that_is_not_negligible():
    """The signature the advice reads from the data alone: the weakest direction is a difference of
    consecutive samples of one output (share 1 for (y(k-1) - y(k-2))^2, 0 for a relation of u(k)
    without outputs, as where the probing is missing), and the probing is at least 1e-4 of u(k)
    (below it, more probing is the cure: a probing of 1e-8 of the reference on the thermal plant
    leaves a difference direction just as weak)."""
    labels = z_labels(1, 2, 1, 2)
    diff = _form(labels, {"y1(k-1)": 1.0, "y1(k-2)": -1.0})
    action = _form(labels, {"u(k)": 1.0, "u(k-1)": 0.3})
    n = {lab: float(lab == "y1(k-1)") - float(lab == "y1(k-2)") for lab in labels}
    times_u = kernel_to_theta(torch.tensor([[n[a] * (b == "u(k)") + n[b] * (a == "u(k)") for b in labels]
                                            for a in labels], dtype=torch.float64) / 2)   # (y(k-1) - y(k-2)) u(k)
    single = _form(labels, {"y1(k-1)": 1.0, "u(k)": 1.0})
    share = difference_share(torch.stack([diff, action, diff + 1e-3 * action, times_u, single]), labels)
    assert share[0] == pytest.approx(1.0) and share[1] == 0.0 and share[2] > 0.99
    assert share[3] == pytest.approx(1.0) and share[4] < 0.9     # a single y sample is not a difference
    monitor = EpisodeMonitor(3, num_features(len(labels)), torch.ones(3), 1e6, labels)
    monitor.weak_vecs[:, :, 0] = torch.stack([diff, diff, action])
    monitor.weak_sizes[:, 0] = 1e-13
    monitor.probe_share = torch.tensor([1e-2, 1e-6, 1e-2], dtype=torch.float64)
    assert monitor.sampling_limited(lost=False).tolist() == [True, False, False]
    assert not monitor.sampling_limited(lost=True).any()           # nothing lost
    assert math.isnan(EpisodeMonitor(1, 3, torch.ones(1), 1e6, ["y(k-1)"]).probe_share[0])
    # a long window: relations with no difference in them come near share 1 (1 - 1/N for
    # y(k-1)^2), so the bound is on what is left off 1, over N; a difference still passes
    long = z_labels(1, 1, 1, 10)
    relations = torch.stack([_form(long, {"y(k-1)": 1.0}), _form(long, {"y(k-1)": 1.0, "y(k-2)": 1.0}),
                             _form(long, {"y(k-3)": 1.0, "y(k-4)": -1.0})])
    monitor = EpisodeMonitor(3, num_features(len(long)), torch.ones(3), 1e6, long)
    monitor.weak_vecs[:, :, 0] = relations
    monitor.weak_sizes[:, 0] = 1e-13
    monitor.probe_share = torch.full((3,), 1e-2, dtype=torch.float64)
    assert monitor.sampling_limited(lost=False).tolist() == [False, False, True]


@pytest.mark.slow
@pytest.mark.parametrize("name, status, T", [("aircraft_pitch", "rank_deficient", 0.3),
                                             ("cart_pendulum", "ill_conditioned", 0.05)])
def test_fast_sampled_plants_name_the_sampling_period_and_a_longer_one_reaches_k_star(name, status, T):
    """Sampled at 10 ms, 100x (pitch: poles 0.95 rad/s) and 20x (cart: +5.6 1/s) faster than their
    dynamics: the direction the data lose (pitch, K 6e-3 off) or excite least (cart, 1e-12 s_max,
    K 4e-3 off) is a difference of consecutive output samples, with the probing 1e-2 and 9e-4 of
    u(k). The message says so and names plant.T. Measured, from the defaults: 10-400x more
    probing left the pitch rank deficient or not converged, K 1e-2 off, and the cart 1e-3 off up
    to 100x (it took 1000x, the probing at u_max); 2-4x the samples, a longer window, 100
    iterations, gamma 0.95 and longer restarted pieces did not reach 1e-6 either. A 30x and a 5x
    longer period (0.3 s, 0.05 s) end ok within 1e-6 (measured 1.3e-9 and 3.2e-10; at 0.2 s and
    0.02 s, 1e-7 and 2.7e-7; the pitch at 0.05 s does not converge in 50 iterations)."""
    learner, _ = _learn(name)
    message = learner.status_details()[0]["message"]
    assert learner.status() == [status], message
    assert "difference of consecutive output samples" in message and "plant.T" in message, message
    learner, error = _learn(name, **{"plant.T": T})
    assert learner.status() == ["ok"] and error < 1e-6, (learner.status_details()[0]["message"], error)


def _learn_servo(name, **overrides):
    return _learn(name, **{"cost.formulation": "servo", **overrides})


@pytest.mark.slow
@pytest.mark.parametrize("name", ["dc_motor_speed", "cruise_control", "two_tanks", "buck_converter",
                                  "servo_position"])
def test_servo_learns_k_star_at_default_settings(name):
    """The servo formulation (the error system's window and rows, the defaults' null): ok within
    1e-6 (measured 2e-13 to 9e-11)."""
    learner, error = _learn_servo(name)
    assert learner.status() == ["ok"] and error < 1e-6, (learner.status_details()[0]["message"], error)


@pytest.mark.slow
@pytest.mark.parametrize("name, named, value", [
    ("thermal", "learner.exploration.scale", 0.5),             # measured: ok 1.7e-6 -> 1.2e-8
    ("quarter_car", "learner.exploration.scale", 2.0),         # ok 2.6e-5 -> 6.9e-7 (0.5: 1.4e-6)
    ("mass_spring_damper", "plant.T", 0.05),                   # ill_conditioned 1.2e-6 -> 6.7e-10
    ("aircraft_pitch", "plant.T", 0.3),                        # rank_deficient, K 4.5 off -> 6.1e-10
])
def test_servo_names_the_setting_that_reaches_k_star(name, named, value):
    """Under servo the window is the error system's (N 3-5), whose weakest directions are weaker:
    four plants end short of 1e-6 at default settings, each with a message naming one setting,
    and that setting applied ends ok within 1e-6. The cart-pendulum (two outputs, one force) is
    refused by the formulation, with cost.formulation: lqt named (test_servo_model.py)."""
    learner, _ = _learn_servo(name)
    assert named in learner.status_details()[0]["message"], learner.status_details()[0]["message"]
    learner, error = _learn_servo(name, **{named: value})
    assert learner.status() == ["ok"] and error < 1e-6, (learner.status_details()[0]["message"], error)
