"""Worked example: the paper's UPS inverter behind a saturating PWM stage, as a Gymnasium env.

The bridge cannot deliver more than its DC bus: the voltage applied to the LC filter is the
command u clipped to ``[-v_dc, v_dc]`` (linear inside), held over each period T. The env's
action space is that interval, so the learner's Gymnasium adapter clips the command to it and
records the clipped voltage as the input applied (the plant is linear in it: no windup). The
learner sees only the env (observation v_o); the plant inside the limits is the paper's linear
inverter, given as ``validation`` so that result.json carries its K* to compare with (and the
check that it predicts the env's data). Three envs, three bus voltages (never reached, grazed
by the optimal loop's transients, cut into at every peak of the 311 V reference), are three
episodes of one run, each learned on one trajectory (bursts) by policy iteration from K = 0
(the open-loop plant is stable). Run from the repository root:

    python examples/saturating_inverter.py [--out examples] [--set learner.method=value_iteration]

It prints the learned gains, K* and the tracking RMS of both on the saturating plant, writes
``saturating_inverter.png`` / ``.pdf`` (the tightest bus) into ``--out`` and the run folder
(result.json, config.yaml) under runs/.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import scipy.linalg

HERE = Path(__file__).resolve().parent
AMPLITUDE = 220 * 2 ** 0.5          # the paper's reference, V
BUS = [1e5, 320.0, 280.0]           # DC bus voltages, V: never reached, grazed, cut into


class SaturatingInverterEnv(gym.Env):
    """States (v_o, i_L) of the inverter's LC filter, zero-order hold of the saturated input."""

    def __init__(self, v_dc: float = 400.0, Lf: float = 3.56e-3, Cf: float = 9.92e-6, r: float = 0.4,
                 Ro: float = 50.0, T: float = 1e-4):
        Ac = np.array([[-1 / (Ro * Cf), 1 / Cf], [-1 / Lf, -r / Lf]])
        Bc = np.array([[0.0], [1 / Lf]])
        E = scipy.linalg.expm(np.block([[Ac, Bc], [np.zeros((1, 3))]]) * T)     # exact ZOH
        self._A, self._B, self.v_dc = E[:2, :2], E[:2, 2:], v_dc
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)
        self.action_space = gym.spaces.Box(-v_dc, v_dc, (1,), np.float64)     # the bus: what can be applied
        self._x = np.zeros(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._x = np.zeros(2)
        return self._x[:1].copy(), {}

    def step(self, action):
        applied = np.clip(np.asarray(action, dtype=np.float64), -self.v_dc, self.v_dc)
        self._x = self._A @ self._x + self._B @ applied
        return self._x[:1].copy(), 0.0, False, False, {}


CONFIG = {
    "name": "saturating_inverter", "seed": 0,
    "plant": {"kind": "gymnasium", "env": "saturating_inverter:SaturatingInverterEnv",
              "kwargs": [{"v_dc": v} for v in BUS]},
    "validation": {"kind": "ups_inverter"},          # the plant inside the limits (slope 1)
    "reference": {"kind": "sinusoid", "freq_hz": 50.0, "amplitude": AMPLITUDE},
    "cost": {"Q": 0.1, "R": 0.001, "gamma": 0.5},
    "learner": {"method": "policy_iteration", "samples": 30, "max_iterations": 40,
                "exploration": {"schedule": "bursts", "lead": 4, "signal": "gaussian", "scale": 0.009}},
    "evaluation": {"steps": 2000},
    "logging": {"tensorboard": False},
}


def main(argv=None) -> int:
    sys.path.insert(0, str(HERE))                    # plant.env names this module
    import matplotlib.pyplot as plt
    import torch
    import yaml

    import torch_msql as tm
    from torch_msql import figures

    args = _parser().parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    run = tm.run_config(CONFIG, root=args.runs, overrides=args.overrides, echo=True)   # a fresh run folder
    result = run.fields
    config = yaml.safe_load((run.run_dir / "config.yaml").read_text())   # the config as resolved, --set included

    K = np.array(result["K"])[:, 0]                  # (episodes, nzp)
    K_star = np.array(result["K_star"])[:, 0]
    print("\nv_dc (V)   status          max|K - K*|/max|K*|   tracking RMS: learned K   K*   (V)")
    for b, v in enumerate(BUS):
        rel = np.abs(K[b] - K_star[b]).max() / np.abs(K_star[b]).max()
        rms, rms_star = (result["evaluation"][k][b] for k in ("tracking_rms", "tracking_rms_star"))
        print(f"{v:9.0f}  {result['status'][b]:14s}  {rel:10.3e}             {_num(rms)}  {_num(rms_star)}")
    print("K* (linearization):", np.array2string(K_star[0], precision=5))
    for b, v in enumerate(BUS):
        print(f"K learned, v_dc = {v:g} V:", np.array2string(K[b], precision=5))

    # the last two periods of the noise-free evaluation on the saturating plant, tightest bus
    problem = tm.problem_from_config(config)
    steps, b = result["evaluation"]["steps"], len(BUS) - 1
    runs = {name: tm.rollout(problem, torch.tensor(np.array(result[key]), dtype=torch.float64), steps)
            for name, key in (("learned K", "K"), ("K* of the linearization", "K_star"))}
    T = config["plant"]["kwargs"][b].get("T", 1e-4)          # the env's period (its default)
    t = np.arange(steps) * T
    keep = t >= t[-1] - 0.04
    with plt.rc_context(figures.STYLE):
        fig, (ax_y, ax_u) = plt.subplots(1, 2, figsize=figures.SIZE, constrained_layout=True)
        ax_y.plot(t[keep], runs["learned K"].r[b, keep, 0].numpy(), "k:", lw=1.2, label="reference r")
        for (name, trace), style in zip(runs.items(), ("C0-", "C3--")):
            ax_y.plot(t[keep], trace.y[b, keep, 0].numpy(), style, lw=1.0, label=name)
            ax_u.plot(t[keep], trace.u[b, keep, 0].numpy(), style, lw=1.0, label=name)    # as applied
        ax_u.axhline(BUS[b], color="0.5", lw=0.8), ax_u.axhline(-BUS[b], color="0.5", lw=0.8)
        ax_y.set(xlabel="time (s)", ylabel="v_o (V)", title=f"output, bus {BUS[b]:g} V")
        ax_u.set(xlabel="time (s)", ylabel="applied bridge voltage (V)", title="applied input (grey: bus)")
        ax_y.set_ylim(-1.8 * AMPLITUDE, 1.2 * AMPLITUDE)          # room for the legend below the troughs
        ax_y.legend(loc="lower center", ncol=2, fontsize="small")
    path = figures.save(fig, out / "saturating_inverter")
    print(f"\nfigure: {path}")
    return 0


def _num(v) -> str:
    return f"{v:10.4f}" if v is not None else "       n/a"


def _parser():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(HERE), help="folder for the figure")
    p.add_argument("--runs", default="runs", help="folder for the run folder")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="change a config key, e.g. --set learner.method=hybrid")
    return p


if __name__ == "__main__":
    sys.exit(main())
