"""Sections (a) and (b): the paper's printed K*, H*, K3 beside ours, and the convergence of
multistep against one-step value iteration (Figs. 4-5), with Figs. 6 and 10."""

from __future__ import annotations

import math

import numpy as np
import torch

from ... import figures as F
from ...learning.base import step_size
from ...learning.identifiability import z_labels
from ...run.build import build_problem
from .common import (PAPER, Context, Figure, Section, fmt, markdown_table, overrides_text, paper_mismatch,
                     printed_match, skip, variant)

__all__ = ["printed_numbers", "convergence", "base_runs"]

ONE_STEP = {"learner.beta": 0.0}


def base_runs(ctx: Context) -> dict:
    """The config as it is, one-step (beta 0), and both under the every_step schedule."""
    every = {"learner.exploration.schedule": "every_step", "learner.max_iterations": ctx.budget.bias_iterations}
    return {"multistep": ctx.run(variant(ctx, "config")),
            "one_step": ctx.run(variant(ctx, "config_one_step", ONE_STEP)),
            "every_step": ctx.run(variant(ctx, "config_every_step", every)),
            "every_step_one_step": ctx.run(variant(ctx, "config_every_step_one_step", {**every, **ONE_STEP}))}


def printed_numbers(ctx: Context) -> Section:
    """(a): K*, H*, K3 of the paper's config against the digits printed in section 4.2."""
    heading = "## (a) The paper's printed K*, H* and K3 beside ours"
    reason = paper_mismatch(ctx.config)
    if reason:
        return skip("paper", heading, reason)
    multi = base_runs(ctx)["multistep"]
    r = multi.result
    K_star = np.array(r["K_star"][0]).reshape(-1)
    H_star = np.array(r["H_star"][0])
    K3 = multi.K_history[3][0].numpy().reshape(-1) if len(multi.K_history) > 3 else None
    paper_K, paper_K3, paper_H = PAPER["K_star"].split(), PAPER["K3"].split(), PAPER["H_star"].split()
    k_ok, h_ok = printed_match(K_star, paper_K), printed_match(H_star, paper_H)
    rows = [[f"K{i + 1}", pk, f"{ks:.6f}", "yes" if k_ok[i] else "**no**", pk3,
             fmt(float(K3[i]), "{:.6f}") if K3 is not None else "n/a"]
            for i, (ks, pk, pk3) in enumerate(zip(K_star, paper_K, paper_K3))]
    K3_paper_err = float(np.abs(np.array([float(v) for v in paper_K3]) - K_star).max())
    paper_digits = max(len(v.lstrip("-").split(".")[1]) for v in paper_K3)
    n = {"K_star_matches_printed": bool(k_ok.all()), "H_star_entries_matching": int(h_ok.sum()),
         "H_star_entries": int(h_ok.size), "K_star": K_star.tolist(),
         "K3_ours": None if K3 is None else K3.tolist(), "K3_paper_minus_K_star_max": K3_paper_err,
         "K3_ours_minus_K_star_max": None if K3 is None else float(np.abs(K3 - K_star).max()),
         "run_iterations": r["iterations"][0], "run_H_error": r["H_error"][0],
         "run_K_error": r["K_error"][0], "run_transitions": r["transitions"][0]}
    ex = ctx.config["learner"]["exploration"]
    side = int(math.isqrt(H_star.size))
    bad = [f"({i // side + 1},{i % side + 1})" for i in np.nonzero(~h_ok)[0]]
    text = [
        heading, "",
        f"The config's ground truth (discounted ARE, eq. 13, through the window reconstruction) against the "
        f"numbers printed in section 4.2. K* matches to every printed digit: "
        f"**{'yes' if n['K_star_matches_printed'] else 'no'}**; H*: **{n['H_star_entries_matching']} of "
        f"{n['H_star_entries']}** entries round to the printed value. K3 is our learned gain after 3 "
        f"iterations of `{ctx.config_path}` ({ex['schedule']} schedule, {ctx.config['learner']['samples']} "
        f"rows per iteration, {ex['signal']} probing of scale {ex['scale']:g}).", "",
        markdown_table(["", "paper K*", "our K*", "K* to printed digits", "paper K3", "our K3"], rows), "",
        f"max|K3 - K*|: paper {K3_paper_err:.1e} (it prints {paper_digits} decimals), ours "
        f"{fmt(n['K3_ours_minus_K_star_max'], '{:.1e}')}. The paper's run converged (by its criterion) at "
        f"iteration 3; ours stopped at iteration {n['run_iterations']} (max|H^(j+1) - H^j| <= "
        f"{ctx.config['learner']['tol']:g} max|H|) with max|H - H*| {fmt(n['run_H_error'])} and max|K - K*| "
        f"{fmt(n['run_K_error'])} after {n['run_transitions']} plant steps.",
    ]
    if bad:
        text.append(f"H* entries that do not round to the printed value: {', '.join(bad)}.")
    return Section("paper", "\n".join(text), n)


def _at(values: list, j: int):
    """Entry j (1-based) of a per-iteration list, or None."""
    return values[j - 1] if len(values) >= j else None


def convergence(ctx: Context) -> Section:
    """(b): max|H^(j+1) - H^j| per iteration, multistep against one-step, bias-free and under
    every_step; Figs. 4-5, 6 (K per iteration) and 10 (N_j)."""
    runs = base_runs(ctx)
    paper = paper_mismatch(ctx.config) is None
    beta = ctx.config["learner"]["beta"]
    schedule = ctx.config["learner"]["exploration"]["schedule"]
    protocol = "every_step (paper's protocol)"
    variants = [(f"multistep (beta {beta:g}), {schedule}", runs["multistep"], PAPER["dH3_multistep"]),
                (f"one-step (beta 0), {schedule}", runs["one_step"], PAPER["dH3_one_step"]),
                (f"multistep (beta {beta:g}), {protocol}", runs["every_step"], PAPER["dH3_multistep"]),
                (f"one-step (beta 0), {protocol}", runs["every_step_one_step"], PAPER["dH3_one_step"])]
    if schedule == "every_step":
        variants = variants[:2]
    dH = {name: [h["dH"][0] for h in run.result["history"]] for name, run, _ in variants}
    fro = {name: [v[0] for v in run.dH_fro] for name, run, _ in variants}
    header = ["variant", *(["paper, j = 3"] if paper else []), "ours, j = 2", "ours, j = 3 (max)",
              "ours, j = 3 (Frobenius)", "ours, j = 4"]
    rows = [[name, *([f"{p:.2e}"] if paper else []), fmt(_at(dH[name], 2)), fmt(_at(dH[name], 3)),
             fmt(_at(fro[name], 3)), fmt(_at(dH[name], 4))] for name, _, p in variants]
    multi, one = variants[0][0], variants[1][0]
    m3, o3 = _at(dH[multi], 3), _at(dH[one], 3)
    ratio = o3 / m3 if m3 and o3 else None
    numbers = {name: {"dH": dH[name], "dH_fro": fro[name], **({"paper": p} if paper else {})}
               for name, _, p in variants}
    numbers["one_step_over_multistep_j3"] = ratio
    text = [
        "## (b) Figs. 4 and 5: max|H^(j+1) - H^j| per iteration", "",
        "The paper does not say which norm it plots; max|.| (the largest absolute entry) is this project's "
        "convergence measure and the one in the figure, the Frobenius norm is given beside it at j = 3. "
        "Iteration j compares H^j with H^(j-1) (j = 1 is the first solve). Rows: the config, and the "
        f"config with {overrides_text(ONE_STEP)}"
        + ("" if schedule == "every_step" else
           ", each also with `learner.exploration.schedule=every_step` (probing at every step of one trajectory, "
           "the paper's protocol)") + ".", "",
        markdown_table(header, rows), "",
        f"One-step / multistep at j = 3: {fmt(ratio, '{:.0f}')}x"
        + (f" (paper: {PAPER['dH3_one_step'] / PAPER['dH3_multistep']:.0f}x)." if paper else "."),
    ]
    marks = {"paper Fig. 4 (multistep), j = 3": (3, PAPER["dH3_multistep"]),
             "paper Fig. 5 (one-step), j = 3": (3, PAPER["dH3_one_step"])} if paper else None
    figs = [Figure("fig04_05_dH", "Figs. 4-5", "max|H^(j+1) - H^j| per iteration, multistep against one-step "
                   "on one log axis" + (", bias-free and under the paper's protocol" if len(variants) > 2 else "")
                   + ("; stars: the paper's j = 3 values." if paper else "."),
                   F.dH_figure(dH, marks))]
    # Fig. 6: the gain components per iteration (episode 0), labelled by the z entries they weigh
    problem = build_problem(ctx.config)
    m, nzp = problem.plant.ninputs, problem.nzp
    zl = z_labels(m, problem.plant.noutputs, problem.exo.nstates, ctx.config["learner"]["window"])[:nzp]
    Kh = torch.stack(runs["multistep"].K_history)[:, 0].reshape(-1, m * nzp).numpy()
    K_star = np.array(runs["multistep"].result["K_star"][0]).reshape(-1)
    labels = zl if m == 1 else [f"{zl[c]} -> u{i + 1}" for i in range(m) for c in range(nzp)]
    figs.append(Figure("fig06_gain", "Fig. 6", f"the components of K per iteration (`{ctx.config_path}`), K* "
                       "dashed.", F.gain_figure(Kh, K_star, labels)))
    used = [h["N_j"] for h in runs["multistep"].result["history"]]
    figs.append(Figure("fig10_Nj", "Fig. 10", f"N_j = 1 + floor({beta:g} sqrt(j)) per iteration; circles: the "
                       f"{len(used)} iterations of the config's run.",
                       F.step_size_figure([step_size(beta, j) for j in range(max(len(used), 20) + 1)], used,
                                          beta=beta)))
    return Section("fig45", "\n".join(text), numbers, figs)
