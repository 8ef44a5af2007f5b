"""Physical plants from textbook models, in their own units (issue 20).

Each :class:`PhysicalPlant` is a continuous-time model ``dx/dt = Ac x + Bc u``, ``y = C x``
with physical parameters, sampled by zero-order hold at a realistic period (``plant.kind:
continuous``, the CLI's own path), with the reference, weights and discount a control engineer
would pick for it: a set point or a sinusoid in the output's units, Bryson's rule for the
weights (``Q = 1 / e_max^2``, ``R = 1 / u_max^2`` per channel, the largest acceptable tracking
error and input), and a discount that fits the sampling. :func:`config` turns one into a
resolved config at the project's defaults, with only what ``build_problem`` demands of a new
user added: ``learner.window`` the observability index (or more), ``learner.samples`` at least
the number of unknowns of H (here: unknowns + 10, as in tests/learning/plant_suite.py).

Sources (parameters as printed there):
  * CTMS: the University of Michigan "Control Tutorials for MATLAB and Simulink" (Messner,
    Tilbury): DC motor speed, cruise control, aircraft pitch, inverted pendulum on a cart.
  * Franklin, Powell, Emami-Naeini, "Feedback Control of Dynamic Systems": the DC servo with the
    armature inductance neglected, the mass-spring-damper.
  * Gillespie, "Fundamentals of Vehicle Dynamics": the quarter-car.
  * Erickson, Maksimovic, "Fundamentals of Power Electronics": the averaged buck converter.
  * Seborg, Edgar, Mellichamp, "Process Dynamics and Control": two tanks in series and the
    two-node (lumped) thermal model.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

from ..learning.features import num_features
from ..run.config import apply_overrides

__all__ = ["PhysicalPlant", "PLANTS", "config", "names"]


@dataclass(frozen=True)
class PhysicalPlant:
    """One plant: ``Ac (n, n)``, ``Bc (n, m)``, ``C (p, n)`` in physical units, period ``T`` (s),
    the ``reference`` config section (exosystem or sinusoid, in the output's units), the weights
    ``Q``, ``R`` (scalars or matrices), ``gamma``, the ``window`` N (the observability index of
    the sampled model) and the ``units`` of u and y, for the report."""

    name: str
    doc: str
    Ac: list
    Bc: list
    C: list
    T: float
    reference: dict
    Q: float | list
    R: float | list
    gamma: float
    window: int
    units: tuple[str, str]
    extra: dict = field(default_factory=dict)       # further config overrides, if any

    @property
    def sizes(self) -> tuple[int, int, int, int]:
        """n, m, p, q."""
        q = len(self.reference["F"]) if self.reference["kind"] == "exosystem" else 2
        return len(self.Ac), len(self.Bc[0]), len(self.C), q


def _set_point(value: float, p: int = 1, channel: int = 0) -> dict:
    """A constant reference ``value`` on output ``channel`` (the others held at 0)."""
    return {"kind": "exosystem", "F": [[1.0]], "w0": [float(value)],
            "Cr": [[1.0 if i == channel else 0.0] for i in range(p)]}


def _dc_motor_speed() -> PhysicalPlant:
    J, b, K, R, L = 0.01, 0.1, 0.01, 1.0, 0.5          # kg m^2, N m s, V/(rad/s), ohm, H
    return PhysicalPlant(
        "dc_motor_speed", "CTMS DC motor speed: states (omega rad/s, i A), input armature voltage V, "
        "output speed rad/s; poles -2.0, -10.0 1/s; T 50 ms; set point 1 rad/s",
        [[-b / J, K / J], [-K / L, -R / L]], [[0.0], [1 / L]], [[1.0, 0.0]], 0.05,
        _set_point(1.0), 1 / 0.1 ** 2, 1 / 10.0 ** 2, 0.9, 2, ("V", "rad/s"))


def _cruise_control() -> PhysicalPlant:
    m, b = 1000.0, 50.0                                 # kg, N s/m
    return PhysicalPlant(
        "cruise_control", "CTMS cruise control: m dv/dt = -b v + u, input traction force N, output "
        "speed m/s; time constant 20 s; T 0.5 s; set point 10 m/s (u about 500 N in steady state)",
        [[-b / m]], [[1 / m]], [[1.0]], 0.5, _set_point(10.0), 1 / 1.0 ** 2, 1 / 500.0 ** 2, 0.95, 1,
        ("N", "m/s"))


def _aircraft_pitch() -> PhysicalPlant:
    return PhysicalPlant(
        "aircraft_pitch", "CTMS aircraft pitch (Boeing longitudinal, linearized): states (angle of "
        "attack rad, pitch rate rad/s, pitch angle rad), input elevator deflection rad, output pitch "
        "angle rad; an integrator; T 10 ms (about 100x faster than the short-period mode); set point "
        "0.2 rad",
        [[-0.313, 56.7, 0.0], [-0.0139, -0.426, 0.0], [0.0, 56.7, 0.0]], [[0.232], [0.0203], [0.0]],
        [[0.0, 0.0, 1.0]], 0.01, _set_point(0.2), 1 / 0.05 ** 2, 1 / 0.3 ** 2, 0.99, 3, ("rad", "rad"))


def _cart_pendulum() -> PhysicalPlant:
    M, m, b, I, g, l = 0.5, 0.2, 0.1, 0.006, 9.8, 0.3   # kg, kg, N s/m, kg m^2, m/s^2, m
    d = I * (M + m) + M * m * l ** 2
    return PhysicalPlant(
        "cart_pendulum", "CTMS inverted pendulum on a cart, linearized upright: states (x m, dx/dt m/s, "
        "phi rad, dphi/dt rad/s), input force on the cart N, outputs cart position m and angle rad; "
        "open-loop unstable (pole +5.6 1/s); T 10 ms; cart set point 0.2 m, angle 0; gamma 0.99",
        [[0, 1, 0, 0], [0, -(I + m * l ** 2) * b / d, m ** 2 * g * l ** 2 / d, 0], [0, 0, 0, 1],
         [0, -m * l * b / d, m * g * l * (M + m) / d, 0]],
        [[0.0], [(I + m * l ** 2) / d], [0.0], [m * l / d]], [[1.0, 0, 0, 0], [0, 0, 1.0, 0]], 0.01,
        _set_point(0.2, p=2), [[1 / 0.05 ** 2, 0.0], [0.0, 1 / 0.05 ** 2]], 1 / 10.0 ** 2, 0.99, 2,
        ("N", "m, rad"))


def _quarter_car() -> PhysicalPlant:
    ms, mu, ks, bs, kt = 300.0, 40.0, 16000.0, 1000.0, 190000.0   # kg, kg, N/m, N s/m, N/m
    kN, cm = 1000.0, 100.0                               # the units of u and y
    return PhysicalPlant(
        "quarter_car", "Gillespie quarter-car with an active force between the masses: states (body "
        "and wheel heights m, their velocities m/s), input force kN, output body height cm (road at "
        "0); body mode 1.1 Hz, wheel hop 11 Hz; T 5 ms; ride-height set point 2 cm",
        [[0, 0, 1, 0], [0, 0, 0, 1], [-ks / ms, ks / ms, -bs / ms, bs / ms],
         [ks / mu, -(ks + kt) / mu, bs / mu, -bs / mu]],
        [[0.0], [0.0], [kN / ms], [-kN / mu]], [[cm, 0, 0, 0]], 0.005, _set_point(2.0),
        1 / 0.5 ** 2, 1 / 1.0 ** 2, 0.99, 4, ("kN", "cm"))


def _thermal() -> PhysicalPlant:
    C1, C2, R12, R2a = 500.0, 2000.0, 0.5, 2.0           # J/K, J/K, K/W, K/W
    return PhysicalPlant(
        "thermal", "Two-node lumped thermal plant (heater element and chamber): states their "
        "temperatures above ambient K, input heater power W, output chamber temperature K; time "
        "constants 198 s and 5050 s; T 10 s; set point 20 K (about 8 W in steady state)",
        [[-1 / (R12 * C1), 1 / (R12 * C1)], [1 / (R12 * C2), -(1 / R12 + 1 / R2a) / C2]],
        [[1 / C1], [0.0]], [[0.0, 1.0]], 10.0, _set_point(20.0), 1 / 1.0 ** 2, 1 / 100.0 ** 2, 0.99, 2,
        ("W", "K"))


def _two_tanks() -> PhysicalPlant:
    A1, A2, R1, R2 = 0.1, 0.1, 600.0, 900.0              # m^2, m^2, s/m^2 (linearized outlets)
    return PhysicalPlant(
        "two_tanks", "Two tanks in series, outlets linearized at the operating point: states the "
        "levels m, input inflow m^3/s, output lower level m; time constants 60 s and 90 s; T 1 s; "
        "set point 0.1 m (inflow about 1.1e-4 m^3/s in steady state)",
        [[-1 / (A1 * R1), 0.0], [1 / (A2 * R1), -1 / (A2 * R2)]], [[1 / A1], [0.0]], [[0.0, 1.0]], 1.0,
        _set_point(0.1), 1 / 0.01 ** 2, 1 / 1e-4 ** 2, 0.99, 2, ("m^3/s", "m"))


def _buck_converter() -> PhysicalPlant:
    L, Cf, Rl, Vin = 100e-6, 100e-6, 5.0, 24.0           # H, F, ohm, V
    return PhysicalPlant(
        "buck_converter", "Averaged buck converter: states (inductor current A, capacitor voltage V), "
        "input duty cycle (0..1), output voltage V; LC resonance 1.6 kHz; T 20 us (50 kHz PWM); set "
        "point 12 V (duty about 0.5)",
        [[0.0, -1 / L], [1 / Cf, -1 / (Rl * Cf)]], [[Vin / L], [0.0]], [[0.0, 1.0]], 20e-6,
        _set_point(12.0), 1 / 0.5 ** 2, 1 / 0.5 ** 2, 0.99, 2, ("duty", "V"))


def _servo_position() -> PhysicalPlant:
    J, b, K, R = 3.2284e-6, 3.5077e-6, 0.0274, 4.0      # kg m^2, N m s, N m/A = V s, ohm
    a = (b + K * K / R) / J
    return PhysicalPlant(
        "servo_position", "DC servo position (CTMS motor position, armature inductance neglected): "
        "states (angle rad, speed rad/s), input voltage V, output angle rad; an integrator and a "
        "pole at -59 1/s; T 2 ms; set point 1 rad",
        [[0.0, 1.0], [0.0, -a]], [[0.0], [K / (J * R)]], [[1.0, 0.0]], 0.002, _set_point(1.0),
        1 / 0.1 ** 2, 1 / 5.0 ** 2, 0.99, 2, ("V", "rad"))


def _mass_spring_damper() -> PhysicalPlant:
    m, k, c = 1.0, 20.0, 0.5                             # kg, N/m, N s/m
    return PhysicalPlant(
        "mass_spring_damper", "Mass-spring-damper: states (position m, velocity m/s), input force N, "
        "output position m; natural frequency 0.71 Hz, damping ratio 0.056; T 10 ms; sinusoidal "
        "reference 0.05 m at 0.5 Hz",
        [[0.0, 1.0], [-k / m, -c / m]], [[0.0], [1 / m]], [[1.0, 0.0]], 0.01,
        {"kind": "sinusoid", "freq_hz": 0.5, "amplitude": 0.05, "phase": 0.0},
        1 / 0.005 ** 2, 1 / 1.0 ** 2, 0.95, 2, ("N", "m"))


PLANTS: dict[str, PhysicalPlant] = {p.name: p for p in (
    _dc_motor_speed(), _cruise_control(), _aircraft_pitch(), _cart_pendulum(), _quarter_car(), _thermal(),
    _two_tanks(), _buck_converter(), _servo_position(), _mass_spring_damper())}


def names() -> list[str]:
    return list(PLANTS)


def config(name: str, overrides: dict | None = None) -> dict:
    """The resolved config of plant ``name`` at the project's defaults (see the module docstring),
    with ``overrides`` (dotted keys) on top."""
    plant = PLANTS[name]
    n, m, p, q = plant.sizes
    l = m * plant.window + p * plant.window + q + m
    raw = {
        "name": name,
        "plant": {"kind": "continuous", "Ac": copy.deepcopy(plant.Ac), "Bc": copy.deepcopy(plant.Bc),
                  "C": copy.deepcopy(plant.C), "T": plant.T},
        "reference": copy.deepcopy(plant.reference),
        "cost": {"Q": plant.Q, "R": plant.R, "gamma": plant.gamma},
        "learner": {"window": plant.window, "samples": max(30, num_features(l) + 10)},
        "logging": {"tensorboard": False, "progress": "never"},
    }
    overrides = {**plant.extra, **(overrides or {})}
    if overrides.get("cost.formulation") == "servo":
        # the servo formulation's window is its error system's index: the defaults (null) find it
        raw["learner"] = {key: None for key in raw["learner"]}
    return apply_overrides(raw, overrides)

