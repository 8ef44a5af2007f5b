"""Sections (d) and (e): the paper's every_step protocol against the bias-free schedule, and
the one-trajectory bursts schedule with its guard."""

from __future__ import annotations

import math

import torch

from ... import figures as F
from ...learning.probing import Probing
from ...run.build import build_problem
from ...system.evaluation import closed_loop_radius
from .common import Context, Figure, Section, fmt, markdown_table, unit, variant

__all__ = ["bias", "bursts", "probing_rms"]


def bias(ctx: Context) -> Section:
    b = ctx.budget
    ex = ctx.config["learner"]["exploration"]
    beta = ctx.config["learner"]["beta"]
    samples = [m * ctx.config["learner"]["samples"] for m in b.bias_multiples]
    rows, numbers, curves = [], {}, {}
    for schedule in ("every_step", "window_start"):
        for bt in (beta, 0.0):
            for L in samples:
                name = f"bias_{schedule}_beta{bt:g}_L{L}"
                r = ctx.run(variant(ctx, name, {"learner.exploration.schedule": schedule, "learner.beta": bt,
                                                "learner.samples": L,
                                                "learner.max_iterations": b.bias_iterations})).result
                numbers[name] = {k: r[k][0] for k in ("iterations", "converged", "transitions", "H_error", "K_error")}
                rows.append([schedule, f"{bt:g}", L, f"{r['iterations'][0]}" + ("" if r["converged"][0] else " (no)"),
                             r["transitions"][0], fmt(r["H_error"][0]), fmt(r["K_error"][0])])
                if L == samples[0]:
                    curves[f"{schedule}, beta {bt:g}"] = [h["H_error"][0] for h in r["history"]]
    es = [numbers[f"bias_every_step_beta{beta:g}_L{L}"]["H_error"] for L in samples]
    ws = [numbers[f"bias_window_start_beta{beta:g}_L{L}"]["H_error"] for L in samples]
    more = ""
    if len(es) > 1 and es[0] is not None and es[-1]:
        more = (f"; {samples[-1] // samples[0]}x the data changes the every_step error by a factor "
                f"{es[0] / es[-1]:.1f}")
    text = [
        "## (d) The paper's protocol (every_step) against the bias-free schedule", "",
        f"`{ctx.config_path}` (gamma {ctx.config['cost']['gamma']}, {ex['signal']} probing of scale {ex['scale']:g}) "
        f"with `learner.exploration.schedule`, `learner.beta` and `learner.samples` (L) as listed, at most "
        f"{b.bias_iterations} iterations. every_step probes every step of one trajectory, so the actions inside "
        "each N_j-step window are not the evaluated policy's and the multistep target is biased; one-step rows "
        "(beta 0) have no such window and no bias.", "",
        markdown_table(["schedule", "beta", "L", "iterations", "transitions", "max\\|H - H*\\|", "max\\|K - K*\\|"],
                       rows), "",
        f"With beta {beta:g}, max|H - H*| is {', '.join(fmt(v) for v in es)} under every_step for L = "
        f"{', '.join(str(L) for L in samples)} against {', '.join(fmt(v) for v in ws)} under window_start"
        f"{more}.",
    ]
    fig = F.error_per_iteration_figure(curves, title=f"max|H - H*| per iteration, L = {samples[0]}: "
                                       "every_step (paper) against window_start")
    return Section("bias", "\n".join(text), numbers,
                   [Figure("bias_every_step", "Bias", "max|H - H*| per iteration under every_step (the paper's "
                           "protocol) and window_start, for both betas of table (d).", fig)])


def probing_rms(config: dict, samples: int = 20000) -> float:
    """The RMS of the config's probing signal (input 1), measured over ``samples`` steps."""
    ex = config["learner"]["exploration"]
    p = Probing(ex["signal"], ex["scale"], 1, 1, seed=config["seed"])
    return float(torch.stack([p(k) for k in range(samples)]).pow(2).mean().sqrt())


def bursts(ctx: Context) -> Section:
    b = ctx.budget
    c = ctx.config
    N = c["learner"]["window"]
    ex = c["learner"]["exploration"]
    runs = [(f"lead N = {N}, {ex['signal']}", {"learner.exploration.lead": N}),
            (f"lead 2N = {2 * N}, {ex['signal']}", {"learner.exploration.lead": 2 * N})]
    white = None
    if ex["signal"] == "paper":           # white probing of the same RMS, to one digit
        white = float(f"{probing_rms(c):.1g}")
        runs += [(f"lead N = {N}, white {white:g}", {"learner.exploration.lead": N,
                                                     "learner.exploration.signal": "gaussian",
                                                     "learner.exploration.scale": white}),
                 (f"lead 2N = {2 * N}, white {white:g}", {"learner.exploration.lead": 2 * N,
                                                         "learner.exploration.signal": "gaussian",
                                                         "learner.exploration.scale": white})]
    if not b.bursts:
        runs = runs[-1:]
    gammas = list(b.gammas)
    rows, numbers = [], {}
    nfeat = None
    u = unit(c)
    bounds = set()
    for label, change in runs:
        name = "bursts_" + label.replace(" ", "").replace(",", "_").replace("=", "").replace(".", "")
        cfg = variant(ctx, name, {"cost.gamma": gammas, "learner.max_iterations": b.max_iterations,
                                  "learner.exploration.schedule": "bursts", **change})
        r = ctx.run(cfg).result
        g = r["guard"]
        problem = build_problem(cfg)
        nfeat = problem.nz * (problem.nz + 1) // 2
        radius = [None] * len(gammas)
        if any(g["tripped"]):     # the gain that was running when the guard tripped, judged with the model
            Kt = torch.tensor([[[math.nan if v is None else v for v in row] for row in K] for K in g["K_tripped"]],
                              dtype=torch.float64)
            rad = closed_loop_radius(problem, torch.nan_to_num(Kt)).tolist()
            radius = [rad[i] if t else None for i, t in enumerate(g["tripped"])]
        min_rank = [min(h["rank"][e] for h in r["history"]) for e in range(len(gammas))]
        numbers[label] = {k: r[k] for k in ("iterations", "converged", "transitions", "H_error", "K_error", "status")}
        numbers[label].update(guard={k: g[k] for k in ("tripped", "tripped_at_iteration", "peak_output", "bound")},
                              radius_of_tripping_gain=radius, min_rank=min_rank)
        bounds.update(float(v) for v in g["bound"])
        for e, gm in enumerate(gammas):
            trip = (f"iteration {g['tripped_at_iteration'][e]} (\\|y\\| {g['peak_output'][e]:.3g} {u}; radius of the "
                    f"running gain {radius[e]:.2f})") if g["tripped"][e] else "no"
            rows.append([label, f"{gm:g}", f"{r['iterations'][e]}" + ("" if r["converged"][e] else " (no)"),
                         r["transitions"][e], fmt(r["H_error"][e]), fmt(r["K_error"][e]), min_rank[e], trip])
    guard = c["learner"]["guard"]
    bound = ", ".join(f"{v:.3g}" for v in sorted(bounds))
    where = (f"|y| <= {guard['max_output']:g} {u}" if guard["max_output"] is not None else
             f"{guard['factor']:g} x the reference size ||Cr|| ||w0||, |y| <= {bound} {u}")
    text = [
        "## (e) One physical trajectory: the bursts schedule and its guard", "",
        "Per row: `learner.exploration.lead` probed steps, the probed first action, N_j - 1 steps of the policy "
        f"alone, on one trajectory that is never reset; `{ctx.config_path}` with "
        "`learner.exploration.schedule=bursts`, the lead and signal as listed"
        + (f" (white {white:g}: Gaussian probing of the RMS of the config's, to one digit)" if white else "")
        + f", the guard at {where}. Compare transitions and accuracy with table (c). The radius is the "
        "closed-loop spectral radius of the gain that was running when the guard tripped, computed from the "
        "model afterwards (above 1: it did destabilize the plant).", "",
        markdown_table(["bursts", "gamma", "iterations", "transitions", "max\\|H - H*\\|", "max\\|K - K*\\|",
                        f"lowest rank (of {nfeat})", "guard tripped"], rows), "",
        _reading(numbers, len(gammas), nfeat, ex["signal"] == "paper"),
    ]
    return Section("bursts", "\n".join(text), {"variants": numbers, "features": nfeat})


def _reading(numbers: dict, episodes: int, nfeat: int, paper_signal: bool) -> str:
    trips = {k: sum(v["guard"]["tripped"]) for k, v in numbers.items()}
    caught = [x for v in numbers.values() for x in v["radius_of_tripping_gain"] if x is not None]
    parts = [f"Guard trips per variant (of {episodes} gammas): "
             + ", ".join(f"{k}: {n}" for k, n in trips.items()) + "."]
    rank_lost = all(r < nfeat for v in numbers.values()
                    for r, t in zip(v["min_rank"], v["guard"]["tripped"]) if t)
    if caught:
        destabilizing = all(x >= 1 for x in caught)
        parts.append(f"The gains the guard caught running had closed-loop radius {min(caught):.2f} to "
                     f"{max(caught):.2f} ({'all' if destabilizing else 'not all'} destabilizing, judged afterwards "
                     "from the model)" + (", and each trip came after the rows had lost rank (lowest-rank column)"
                                          if rank_lost else "") + ".")
        if rank_lost:
            parts.append("With lead N the state x[k-N] at each window start is excited only by what is left of "
                         "earlier probing, which a fast closed loop erases within the N_j - 1 clean steps; lead "
                         "2N excites x[k-N] as well."
                         + (" The eq. 47 signal, sampled at the burst stride lead + N_j, aliases to a few slow "
                            "tones." if paper_signal else ""))
    return " ".join(parts)
