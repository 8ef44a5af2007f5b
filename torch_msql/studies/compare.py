"""Compare the Q-kernel learner with the alternatives the paper rejects (issue 5).

    torch-msql compare --out DIR [--critic-iterations 40]

Runs, on the paper's plant at gamma 0.009 (the paper's) and 0.9: multistep value iteration on
the Q-kernel (with the paper's eq. 47 probing, and with the critic's probing), the MLP
actor-critic (``method: critic``, same data stream as the kernel learner with that probing),
gradient descent through the simulator (``method: bptt``, L-BFGS; Adam too at gamma 0.009),
and K = 0 as the do-nothing reference. Every run is built from the committed configs
(``configs/paper*.yaml``, ``critic*.yaml``, ``bptt*.yaml``) by the same code as the CLI. For each:
transitions (plant steps; for bptt simulated through the known model), wall time of the
learning loop, the final ``max|K - K*|``, the excess closed-loop cost ``J(K)/J(K*) - 1`` from 64
consistent excited windows that no learner saw (:mod:`.policy_cost`, seed 2024, horizon with
``gamma^T <= 1e-12``), and the tracking RMS of the noise-free rollout (as in result.json).
Writes ``comparison.md``, ``comparison.png`` (gain error against transitions) and
``comparison.json`` into DIR. K* comes from the Riccati solution, never from a learner.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from pathlib import Path

import torch
import yaml

from ..run.build import build_learner, build_problem
from ..run.config import resolve_config
from ..system.evaluation import rollout, tracking_rms
from ..system.evaluation import cost_horizon, cost_ratio, excited_windows
from ..run.rundir import atomic_write_json, atomic_write_text

__all__ = ["CASES", "run_case", "compare", "main"]

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
EVAL_SEED, EVAL_WINDOWS = 2024, 64


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in over.items():
        out[key] = _merge(out.get(key) or {}, value) if isinstance(value, dict) else value
    return out


def _raw(name: str) -> dict:
    return yaml.safe_load((CONFIGS / name).read_text())


def cases(critic_iterations: int) -> list[dict]:
    """(gamma, label, raw config) of every run, from the committed configs."""
    out = []
    for gamma, suffix in ((0.009, ""), (0.9, "_gamma09")):
        paper = _raw(f"paper{suffix}.yaml")
        critic = _raw(f"critic{suffix}.yaml")
        bptt = _raw(f"bptt{suffix}.yaml")
        critic_probe = {"learner": {"exploration": critic["learner"]["exploration"]}}
        out += [
            (gamma, "kernel VI (eq. 47 probing)", paper),
            (gamma, "kernel VI (critic's probing)", _merge(paper, critic_probe)),
            (gamma, "critic: MLP Q + linear actor", _merge(critic, {"learner": {"max_iterations": critic_iterations}})),
            (gamma, "BPTT, L-BFGS (knows the model)", bptt),
        ]
        if gamma < 0.5:   # Adam needs about 1300 steps (5 min here) at gamma 0.9
            out.append((gamma, "BPTT, Adam (knows the model)",
                        _merge(bptt, {"learner": {"max_iterations": 600, "bptt": {"optimizer": "adam"}}})))
        out.append((gamma, "K = 0 (no learning)", None))
    return [{"gamma": g, "label": label, "raw": raw} for g, label, raw in out]


CASES = cases


def _evaluate(problem, config: dict, K: torch.Tensor, K_star: torch.Tensor) -> dict:
    ev = config["evaluation"]
    windows = excited_windows(problem, EVAL_WINDOWS, seed=EVAL_SEED)
    ratio = cost_ratio(problem, K, K_star, windows, cost_horizon(problem.gamma))
    with torch.no_grad():
        rms = tracking_rms(rollout(problem, K, ev["steps"]).e, ev["tail"])
        rms_star = tracking_rms(rollout(problem, K_star, ev["steps"]).e, ev["tail"])
    return {"K_error": float((K - K_star).abs().max()), "excess_cost": float(ratio[0]) - 1.0,
            "tracking_rms": float(rms[0]), "tracking_rms_star": float(rms_star[0])}


def run_case(case: dict, reference: dict) -> dict:
    """Run one case; ``reference``: the resolved paper config of that gamma (for K = 0)."""
    raw = case["raw"]
    config = resolve_config(raw if raw is not None else reference)
    torch.manual_seed(config["seed"])
    problem = build_problem(config)
    truth = problem.ground_truth()
    if raw is None:
        K0 = torch.zeros_like(truth.K)
        return {**case, "raw": None, "method": "none", "transitions": 0, "wall_s": 0.0,
                "status": "-", "iterations": 0, "curve": [], **_evaluate(problem, config, K0, truth.K)}
    learner = build_learner(config, problem)
    curve = [(int(learner.transitions[0]), float((learner.K - truth.K).abs().max()))]
    start = time.perf_counter()
    while not learner.done:
        learner.step()
        curve.append((int(learner.transitions[0]), float((learner.K - truth.K).abs().max())))
    wall = time.perf_counter() - start
    out = {**case, "raw": raw, "method": config["learner"]["method"], "transitions": curve[-1][0],
           "wall_s": wall, "status": learner.status()[0], "iterations": int(learner.iterations[0]),
           "curve": curve, **_evaluate(problem, config, learner.K, truth.K)}
    if learner.evaluations is not None:
        out["evaluations"] = learner.evaluations
    return out


def _fmt(v: float, spec: str = ".2e") -> str:
    return "n/a" if v is None or not math.isfinite(v) else format(v, spec)


def table(results: list[dict]) -> str:
    lines = ["| gamma | method | transitions | wall time (s) | max\\|K - K*\\| | J(K)/J(K*) - 1 | "
             "tracking RMS (K*) | iterations | status |", "|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for r in results:
        steps = f"{r['iterations']}" + (f" ({r['evaluations']} rollouts)" if "evaluations" in r else "")
        lines.append(f"| {r['gamma']} | {r['label']} | {r['transitions']:,} | {r['wall_s']:.1f} | "
                     f"{_fmt(r['K_error'])} | {_fmt(r['excess_cost'])} | {_fmt(r['tracking_rms'], '.4f')} "
                     f"({_fmt(r['tracking_rms_star'], '.4f')}) | {steps} | {r['status']} |")
    return "\n".join(lines)


def figure(results: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gammas = sorted({r["gamma"] for r in results})
    fig, axes = plt.subplots(1, len(gammas), figsize=(5.2 * len(gammas), 4.3), sharey=True)
    for ax, g in zip(axes, gammas):
        for r in results:
            if r["gamma"] != g:
                continue
            if not r["curve"]:
                ax.axhline(r["K_error"], color="0.6", ls=":", lw=1, label=r["label"])
                continue
            x, y = zip(*r["curve"])
            y = [max(v, 1e-13) if math.isfinite(v) else float("nan") for v in y]
            ax.plot(x, y, marker=".", ms=3, lw=1.2, label=r["label"])
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f"gamma = {g}")
        ax.set_xlabel("transitions (plant steps; BPTT: simulated with the model)")
        ax.grid(True, which="major", alpha=0.3)
    axes[0].set_ylabel("max|K - K*|")
    handles = {}
    for ax in axes:
        for h, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, h)
    fig.legend(handles.values(), handles.keys(), loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _summary(results: list[dict]) -> list[str]:
    """Sentences read off the numbers (no claim that a rerun could contradict)."""
    out = []
    for g in sorted({r["gamma"] for r in results}):
        rows = {r["label"]: r for r in results if r["gamma"] == g}
        kernel, critic = rows["kernel VI (critic's probing)"], rows["critic: MLP Q + linear actor"]
        zero = rows["K = 0 (no learning)"]
        bp = rows["BPTT, L-BFGS (knows the model)"]
        out.append(
            f"- gamma {g}: kernel VI reached max|K - K*| = {_fmt(kernel['K_error'])} with "
            f"{kernel['transitions']:,} transitions ({kernel['wall_s']:.1f} s); the critic "
            f"{_fmt(critic['K_error'])} with {critic['transitions']:,} ({critic['wall_s']:.1f} s, "
            f"status {critic['status']}), against {_fmt(zero['K_error'])} for K = 0; its excess cost "
            f"{_fmt(critic['excess_cost'])} against {_fmt(zero['excess_cost'])} for K = 0 and "
            f"{_fmt(kernel['excess_cost'])} for kernel VI. BPTT (model known) reached "
            f"{_fmt(bp['K_error'])} in {bp['iterations']} L-BFGS steps, {bp.get('evaluations', 0)} "
            f"rollouts, {bp['transitions']:,} simulated plant steps ({bp['wall_s']:.1f} s).")
    return out


def compare(out: str | Path, critic_iterations: int = 40, echo: bool = True) -> list[dict]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    refs = {}
    for case in cases(critic_iterations):
        if case["gamma"] not in refs:
            refs[case["gamma"]] = _raw("paper.yaml" if case["gamma"] < 0.5 else "paper_gamma09.yaml")
        r = run_case(case, refs[case["gamma"]])
        results.append(r)
        if echo:
            print(f"gamma {r['gamma']:<6} {r['label']:34s} transitions {r['transitions']:>9,}  "
                  f"{r['wall_s']:7.1f} s  max|K-K*| {_fmt(r['K_error'])}  J/J*-1 {_fmt(r['excess_cost'])}  "
                  f"{r['status']}", flush=True)
    write(results, out, critic_iterations)
    return results


def write(results: list[dict], out: Path, critic_iterations: int) -> None:
    """comparison.png, comparison.md and comparison.json from the results."""
    figure(results, out / "comparison.png")
    md = [
        "# Kernel learner against the alternatives the paper rejects",
        "",
        "Produced by `torch-msql compare --out docs` (issue 5) on the paper's UPS inverter "
        "(Ro = 50 ohm, 50 Hz reference, Q 0.1, R 0.001, N = 2, beta 4), at the paper's gamma 0.009 and "
        "at gamma 0.9. Configs: `configs/paper.yaml`, `paper_gamma09.yaml` (kernel VI, eq. 47 probing), "
        "the same with the critic's probing (Gaussian, scale 0.5), `critic.yaml`, `critic_gamma09.yaml` "
        f"(run for {critic_iterations} iterations here), `bptt.yaml`, `bptt_gamma09.yaml`.",
        "",
        "- transitions: plant steps the learner took (kernel VI and critic: from `rollouts.collect`; "
        "BPTT: simulated through the known model, rollouts x horizon x windows).",
        "- wall time: the learning loop only, on the machine that ran it (shared, 2 cores: "
        "timings are indicative).",
        f"- J(K)/J(K*) - 1: discounted cost from {EVAL_WINDOWS} consistent excited initial windows "
        f"(seed {EVAL_SEED}, no learner saw them), horizon with gamma^T <= 1e-12.",
        "- tracking RMS: noise-free rollout from x0 = 0 (second half), in brackets the same for K*.",
        "- K* is the Riccati solution (`riccati.ground_truth`).",
        "- the critic's settings (rows, replay, epochs, learning rates) are in its configs, with the "
        "actor learning rates that were tried and dropped noted beside them.",
        "",
        table(results),
        "",
        "![gain error against transitions](comparison.png)",
        "",
        "## Read off the table",
        "",
        *_summary(results),
        "",
    ]
    atomic_write_text(out / "comparison.md", "\n".join(md))
    atomic_write_json(out / "comparison.json", {"critic_iterations": critic_iterations, "results":
                      [{k: v for k, v in r.items() if k != "raw"} for r in results]})


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="torch-msql compare", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="folder for comparison.md, .png, .json")
    p.add_argument("--critic-iterations", type=int, default=40, help="iterations of the critic runs")
    p.add_argument("--replot", action="store_true", help="rewrite the figure and table from DIR's "
                   "comparison.json instead of running")
    args = p.parse_args(argv)
    if args.replot:
        saved = json.loads((Path(args.out) / "comparison.json").read_text())
        write(saved["results"], Path(args.out), saved["critic_iterations"])
    else:
        compare(args.out, args.critic_iterations)
    return 0


if __name__ == "__main__":
    sys.exit(main())
