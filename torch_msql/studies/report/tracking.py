"""Section (g): does the output follow the reference? The config under the paper's lqt cost and
under the internal-model (servo) formulation at gamma 1, and both learned gains after a load step
without relearning (the inverter's Ro halved)."""

from __future__ import annotations

from ... import figures as F
from ...run.build import build_problem
from ...system.tracking import plot_steps, tracking_ratio, tracking_trajectory
from .common import Context, Figure, Section, fmt, markdown_table, skip, unit, variant

__all__ = ["tracking"]

HEADING = "## (g) Tracking: the paper's cost against the internal-model (servo) formulation"
# The servo run: gamma 1, and the learner's defaults where the paper's settings fit the lqt
# problem only (its window and rows are too few for the error system, its probing too small).
SERVO = {"cost.formulation": "servo", "cost.gamma": 1.0, "learner.window": None, "learner.samples": None,
         "learner.exploration.signal": "gaussian", "learner.exploration.scale": 0.05,
         "learner.exploration.relative": True}


def _K_error(result: dict) -> float:
    import numpy as np
    K, K_star = np.asarray(result["K"][0]), np.asarray(result["K_star"][0])
    return float(np.abs(K - K_star).max() / np.abs(K_star).max())


def tracking(ctx: Context) -> Section:
    if ctx.config["plant"]["kind"] != "ups_inverter":
        return skip("tracking", HEADING, "the load step halves the inverter's Ro (plant.kind ups_inverter)")
    Ro = ctx.config["plant"]["Ro"]
    Ro = Ro[0] if isinstance(Ro, list) else Ro
    rows, numbers, figs = [], {}, []
    for label, overrides in (("lqt", {}), ("servo", SERVO)):
        cfg = variant(ctx, f"tracking_{label}", overrides)
        run = ctx.run(cfg)
        res = run.result
        problem = build_problem(cfg)
        after = build_problem(variant(ctx, f"tracking_{label}_after", {**overrides, "plant.Ro": Ro / 2}))
        import torch
        K = torch.as_tensor(res["K"], dtype=torch.float64)
        before_ratio, after_ratio = (float(tracking_ratio(p, K)[0]) for p in (problem, after))
        gamma = cfg["cost"]["gamma"]
        gamma = gamma[0] if isinstance(gamma, list) else gamma
        numbers[label] = {"gamma": gamma, "status": res["status"][0], "K_error_relative": _K_error(res),
                          "ratio": before_ratio, "ratio_star": res["tracking"]["ratio_star"][0],
                          "ratio_after_load_step": after_ratio, "iterations": res["iterations"][0],
                          "overrides": overrides}
        rows.append([label, f"{gamma:g}", res["status"][0], fmt(_K_error(res)), fmt(before_ratio),
                     fmt(res["tracking"]["ratio_star"][0]), fmt(after_ratio)])
        steps = plot_steps(problem, K)
        y0, r = tracking_trajectory(problem, K, steps)
        y1, _ = tracking_trajectory(after, K, steps)
        T = cfg["plant"]["T"]
        T = T[0] if isinstance(T, list) else T
        t = [k * T for k in range(steps)]
        fig = F.run_tracking_figure(t, r[0], {f"Ro {Ro:g} ohm (learned)": y0[0],
                                              f"Ro {Ro / 2:g} ohm (not relearned)": y1[0]},
                                    unit=unit(cfg), title=f"Tracking under {label} (gamma {gamma:g})")
        figs.append(Figure(f"tracking_{label}", f"Tracking, {label}",
                           f"y and r of the gain learned under {label}, on the plant it learned on and after Ro "
                           "is halved without relearning; below, e = y - r.", fig))
    lines = [
        HEADING, "",
        "The paper's discounted cost trades the tracking error against the input, so its optimum K* keeps a "
        "steady-state error; the servo formulation (`cost.formulation: servo`) learns the controller with "
        "the reference's internal model, whose optimum at gamma 1 drives e to zero. The servo run uses "
        f"`{', '.join(f'{k}: {v}' for k, v in SERVO.items())}`. RMS(e)/RMS(r) is the steady state of the "
        "true plant in closed loop (result.json's `tracking`); after the load step the learned gain is "
        "closed around the changed plant as it is.", "",
        markdown_table(["formulation", "gamma", "status", "max\\|K - K*\\| / max\\|K*\\|", "RMS(e)/RMS(r), K",
                        "RMS(e)/RMS(r), K*", f"RMS(e)/RMS(r) after Ro {Ro:g} -> {Ro / 2:g} ohm"], rows),
    ]
    return Section("tracking", "\n".join(lines), numbers, figs)
