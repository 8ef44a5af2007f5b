"""Figs. 2, 3, 7, 8 (one physical trajectory: learning, then the learned policy alone) and
Fig. 9 (the tracking error for each load resistance)."""

from __future__ import annotations

import time

import numpy as np
import torch

from ... import figures as F
from ...run.build import build_learner, build_probing, build_problem
from ...system.evaluation import rollout
from ...system.trace import Trace
from .common import PAPER, Context, Figure, Section, log, paper_mismatch, period, skip, unit, variant

__all__ = ["time_plots", "ro_sweep"]


def time_plots(ctx: Context) -> Section:
    """Learn on one trajectory (bursts schedule, lead 2N) and run the learned policy on, noise-free."""
    N = ctx.config["learner"]["window"]
    overrides = {"learner.exploration.schedule": "bursts", "learner.exploration.lead": 2 * N,
                 "learner.max_iterations": ctx.budget.max_iterations}
    cfg = variant(ctx, "trajectory", overrides)
    start = time.perf_counter()
    problem = build_problem(cfg)
    truth = problem.ground_truth()
    T = period(cfg)
    run_on = int(round(ctx.budget.run_on_s / T)) if T else ctx.budget.run_on_samples
    with Trace(problem) as trace:
        learner = build_learner(cfg, problem, probing=trace.tap(build_probing(cfg, problem)))
        while not learner.done:
            learner.step()
        learn_end = len(trace)
        state = learner.state
        for _ in range(run_on):                       # the learned policy alone, no probing
            state, _, _ = problem.step(state, problem.policy(learner.K, state))
    a = trace.arrays()
    scale = T or 1.0
    t = np.arange(a["e"].shape[1]) * scale
    end = learn_end * scale
    y_tail, r_tail, e_tail = (a[k][0, learn_end:, 0] for k in ("y", "r", "e"))
    numbers = {"learn_end_samples": learn_end, "learn_end_s": end if T else None,
               "iterations": int(learner.iterations[0]), "K_error": float((learner.K - truth.K).abs().max()),
               "status": learner.status(), "run_on_samples": run_on,
               "y_peak_after_learning": float(y_tail.abs().max()), "r_peak_after_learning": float(r_tail.abs().max()),
               "e_peak_after_learning": float(e_tail.abs().max()), "seconds": time.perf_counter() - start}
    log(f"trajectory: {numbers['seconds']:.1f} s")
    u = unit(cfg)
    tu = "s" if T else "samples"
    paper_end = PAPER["probing_end_s"] if paper_mismatch(ctx.config) is None else None
    how = (f"`{ctx.config_path}` with " + ", ".join(f"`{k}={v}`" for k, v in overrides.items()))
    figs = [
        Figure("fig02_tracking", "Fig. 2", f"y against r (output 1) on one physical trajectory: learning ({how}), "
               "then the learned policy alone.", F.tracking_figure(t, a["y"][0, :, 0], a["r"][0, :, 0], end, u, tu)),
        Figure("fig03_error", "Fig. 3", "the tracking error of the same run.",
               F.error_figure(t, a["e"][0, :, 0], end, u, tu)),
        Figure("fig07_input", "Fig. 7", "the control input (input 1) of the same run.",
               F.input_figure(t, a["u"][0, :, 0], end, u, tu)),
        Figure("fig08_probing", "Fig. 8", "the probing signal; zero after learning ends"
               + (f" (the paper: at {paper_end} s)." if paper_end else "."),
               F.probing_figure(t, a["probe"][0, :, 0], end, paper_end, u, tu)),
    ]
    return Section("trajectory", "", numbers, figs)


def ro_sweep(ctx: Context) -> Section:
    """Fig. 9: one batched run, one episode per load resistance, each learning its own K."""
    if ctx.config["plant"]["kind"] != "ups_inverter":
        return skip("ro_sweep", "## Fig. 9", "it sweeps the inverter's load resistance, and the plant is not "
                    f"an inverter (plant.kind {ctx.config['plant']['kind']})")
    ro = list(ctx.budget.ro)
    cfg = variant(ctx, "ro_sweep", {"plant.Ro": ro})
    run = ctx.run(cfg)
    problem = build_problem(cfg)
    K = torch.tensor(run.result["K"], dtype=torch.float64)
    T = period(cfg)
    steps = int(round(ctx.budget.run_on_s / T))
    e = rollout(problem, K, steps).e[:, :, 0]
    errs = [v for v in run.result["K_error"] if v is not None]
    numbers = {"Ro": ro, "K_error": run.result["K_error"], "iterations": run.result["iterations"],
               "tracking_rms": run.result["evaluation"]["tracking_rms"]}
    caption = (f"the tracking error of the learned policy (noise-free, from x0 = 0) for Ro = {ro[0]:g} to {ro[-1]:g} "
               f"ohm, one batched run of {len(ro)} episodes (`plant.Ro` a list; each learned its own K; max|K - K*| "
               f"at most {max(errs):.1e}). The lower panel shows each curve minus the middle Ro's.")
    fig = F.ro_sweep_figure(np.arange(steps) * T, e, ro, unit(cfg))
    return Section("ro_sweep", "", numbers, [Figure("fig09_ro_sweep", "Fig. 9", caption, fig)])
