"""Plants for the servo formulation's tests, each from a textbook model in its own units, with the
reference it tracks: (continuous Ac, Bc, C, sampling period T) and an exosystem (F, w0, Cr)."""

from __future__ import annotations


import numpy as np

G = 9.81


def dc_motor_speed():
    """DC-motor speed (Control Tutorials for MATLAB, 'Motor speed'): J 0.01 kg m^2, b 0.1 N m s,
    Ke = Kt 0.01, R 1 ohm, L 0.5 H; states (omega rad/s, i A), input V, output omega; a 1 rad/s
    set point sampled every 0.05 s."""
    J, b, K, R, L = 0.01, 0.1, 0.01, 1.0, 0.5
    Ac = [[-b / J, K / J], [-K / L, -R / L]]
    return dict(Ac=Ac, Bc=[[0.0], [1 / L]], C=[[1.0, 0.0]], T=0.05,
                reference=dict(kind="exosystem", F=[[1.0]], w0=[1.0], Cr=[[1.0]]))


def cart_position_sine():
    """A 1 kg cart on a damped rail (viscous friction 0.5 N s/m), force input in N, position output in
    m: an integrator. Tracks a 0.2 Hz, 0.1 m sinusoid sampled every 0.2 s."""
    m, c = 1.0, 0.5
    return dict(Ac=[[0.0, 1.0], [0.0, -c / m]], Bc=[[0.0], [1 / m]], C=[[1.0, 0.0]], T=0.2,
                reference=dict(kind="sinusoid", freq_hz=0.2, amplitude=0.1, phase=0.0))


def maglev_set_point():
    """A magnetic levitation ball linearized at a 10 mm gap (open-loop unstable, pole at +sqrt(2g/x0)
    = 44.3 1/s): x'' = (2g/x0) x - (2g/i0) i with i0 = 0.8 A; states in m and m/s, input the coil
    current in A, output the gap deviation as the sensor reports it, in mm; a 1 mm set point
    sampled every 20 ms."""
    x0, i0 = 0.01, 0.8
    return dict(Ac=[[0.0, 1.0], [2 * G / x0, 0.0]], Bc=[[0.0], [-2 * G / i0]], C=[[1000.0, 0.0]], T=0.02,
                reference=dict(kind="exosystem", F=[[1.0]], w0=[1.0], Cr=[[1.0]]))


def two_by_two():
    """A 2x2 MIMO plant: two carts of 1 and 2 kg coupled by a 2 N/m spring, dampers 0.8 and 0.5 N s/m,
    a force on each (N), both positions measured (m). Set points 0.1 m and -0.05 m, sampled every 0.5 s."""
    m1, m2, k, c1, c2 = 1.0, 2.0, 2.0, 0.8, 0.5
    Ac = [[0, 1, 0, 0], [-k / m1, -c1 / m1, k / m1, 0], [0, 0, 0, 1], [k / m2, 0, -k / m2, -c2 / m2]]
    Bc = [[0, 0], [1 / m1, 0], [0, 0], [0, 1 / m2]]
    C = [[1, 0, 0, 0], [0, 0, 1, 0]]
    return dict(Ac=Ac, Bc=Bc, C=C, T=0.5,
                reference=dict(kind="exosystem", F=np.eye(2).tolist(), w0=[0.1, -0.05], Cr=np.eye(2).tolist()))


SERVO_PLANTS = {"dc_motor_speed": dc_motor_speed, "cart_position_sine": cart_position_sine,
                "maglev_set_point": maglev_set_point, "two_by_two": two_by_two}


def servo_config(name: str, **learner) -> dict:
    """A raw train config of plant ``name`` under the servo formulation at gamma 1, every learner
    setting at its default (window and samples: null, automatic) unless given."""
    spec = SERVO_PLANTS[name]()
    ref = dict(spec["reference"])
    if ref["kind"] == "sinusoid":
        ref["T"] = spec["T"]
    return {"name": f"servo-{name}", "seed": 0,
            "plant": {"kind": "continuous", "Ac": spec["Ac"], "Bc": spec["Bc"], "C": spec["C"], "T": spec["T"]},
            "reference": ref, "cost": {"Q": 1.0, "R": 0.01, "gamma": 1.0, "formulation": "servo"},
            "learner": dict(learner)}
