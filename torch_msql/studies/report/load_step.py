"""Section (f): the load step of the online mode (the paper's adaptivity claim, carried further)."""

from __future__ import annotations

import time

from ... import figures as F
from ...run.online import run_online
from .common import Context, Figure, Section, fmt, log, markdown_table, skip, unit, variant

__all__ = ["load_step"]

HEADING = "## (f) The load step"


def load_step(ctx: Context) -> Section:
    base = ctx.online
    if base is None:
        return skip("load_step", HEADING, "no --online-config was given and the config has no "
                    "online.plant_after")
    oc = base["online"]
    b = ctx.budget
    rows, numbers, figs = [], {}, []
    u = unit(base)
    for gamma in b.online_gammas or tuple(dict.fromkeys((base["cost"]["gamma"], 0.5))):
        overrides = {"cost.gamma": gamma}
        if gamma != base["cost"]["gamma"]:
            overrides["learner.tol"] = max(base["learner"]["tol"], 1e-9)
        if b.online_steps is not None:
            overrides["online.steps"], overrides["online.step_at"] = b.online_steps
        cfg = variant(ctx, f"online_gamma{gamma:g}", overrides, base=base)
        start = time.perf_counter()
        r = run_online(cfg, ctx.run.runs_dir / cfg["name"], echo=False)
        log(f"{cfg['name']}: {time.perf_counter() - start:.1f} s")
        numbers[f"gamma {gamma:g}"] = {k: r[k] for k in (
            "detected_at", "recovered_at", "detection_delay_samples", "recovery_samples", "recovery_s",
            "K_error_after", "H_error_after", "false_alarms", "status", "step_at", "threshold")}
        numbers[f"gamma {gamma:g}"]["overrides"] = overrides
        rows.append([f"{gamma:g}", r["step_at"], r["false_alarms"], fmt(r["detection_delay_samples"], "{}"),
                     fmt(r["recovery_s"], "{:.4f}"), fmt(r["K_error_after"][0]), fmt(r["H_error_after"][0]),
                     r["status"][0]])
        figs.append(Figure(f"load_step_gamma{gamma:g}", f"Load step, gamma {gamma:g}",
                           "tracking error, probing, the detector against its threshold, and the gain error "
                           "against K* before and after, through the load step.", F.load_step_figure(r, u)))
    ex = base["learner"]["exploration"]
    change = ", ".join(f"{k} {base['plant'].get(k)} -> {v}" for k, v in oc["plant_after"].items())
    lines = [
        f"{HEADING}: {change} in the middle of the run", "",
        f"`torch-msql online --config {ctx.online_path}`, at each gamma with the overrides in report.json: one "
        f"trajectory, the {ex['schedule']} schedule (lead {ex['lead']}), {ex['signal']} probing of scale "
        f"{ex['scale']:g}. The plant changes at sample step_at without telling the controller; the detector is "
        "the relative Bellman residual of the running policy under its own learned kernel, averaged over "
        f"{oc['window']} samples, threshold {oc['threshold']:g}; on detection value iteration re-learns from the "
        "current H, K (no model), then the policy runs alone.", "",
        markdown_table(["gamma", "step at (sample)", "false alarms", "detection delay (samples)",
                        "time to recover (s)", "max\\|K - K*(after)\\|", "max\\|H - H*(after)\\|", "status"], rows), "",
        "*time to recover*: from the load step to the end of re-learning (probing off, the new gain running).",
    ]
    return Section("load_step", "\n".join(lines), numbers, figs)
