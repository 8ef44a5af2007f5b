"""Compare the Q-kernel learner with the alternatives the paper rejects (issue 5).

    torch-msql compare --out DIR [--config BASE] [--set KEY=VALUE ...] [--gammas 0.009,0.9]
                       [--critic-iterations 40] [--replot]

Runs, on the base config's plant, reference and cost (default: the paper's experiment, shipped
as the preset ``paper``; the ``--set`` overrides apply to the base) at each gamma: multistep
value iteration on the Q-kernel (with the base config's probing, and with the critic's), the MLP
actor-critic (``method: critic``, same data stream as the kernel learner with that probing),
gradient descent through the simulator (``method: bptt``, L-BFGS; Adam too at gamma < 0.5), and
K = 0 as the do-nothing reference. The critic's and BPTT's settings are the ``learner`` sections
of the presets ``critic``/``bptt`` (gamma below 0.5) and ``critic_gamma09``/``bptt_gamma09``
(above), applied to the base config with :func:`apply_overrides`. For each: transitions (plant
steps; for bptt simulated through the known model), wall time of the learning loop, the final
``max|K - K*|``, the excess closed-loop cost ``J(K)/J(K*) - 1`` from 64 consistent excited
windows that no learner saw (seed 2024, horizon with ``gamma^T <= 1e-12``), and the tracking RMS
of the noise-free rollout (as in result.json). Writes ``comparison.md``, ``comparison.png`` and
``comparison.pdf`` (gain error against transitions) and ``comparison.json`` into DIR (which may
be docs/: only the files of an earlier comparison are replaced). K* comes from the Riccati
solution.
"""

from __future__ import annotations

import json
import math
import platform
import sys
import time
from pathlib import Path

import torch

from ..errors import ConfigError
from ..run.build import build_learner, build_problem
from ..run.config import apply_overrides
from ..run.exits import command_parser, run_main
from ..run.rundir import atomic_write_json, atomic_write_text
from ..system.evaluation import cost_horizon, cost_ratio, excited_windows, rollout, tracking_rms
from .. import figures as F
from .describe import describe
from .outputs import claim_outputs
from .presets import config_or_preset, load_preset

__all__ = ["TITLE", "cases", "compare", "main", "run_case"]

EVAL_SEED, EVAL_WINDOWS = 2024, 64
TITLE = "# Kernel learner against the alternatives the paper rejects"
OUTPUTS = ("comparison.json", "comparison.png", "comparison.pdf")
ADAM = {"learner.max_iterations": 600, "learner.bptt.optimizer": "adam"}   # about 1300 steps at gamma 0.9


def _method(preset: str, gamma: float) -> dict:
    """The learner section of ``preset`` (below 0.5) or ``preset_gamma09`` (above) for ``gamma``."""
    return load_preset(preset if gamma < 0.5 else f"{preset}_gamma09")["learner"]


def cases(base: dict, gammas, critic_iterations: int) -> list[dict]:
    """Every run: gamma, label and the resolved config (None: K = 0), all from ``base``."""
    out = []
    kernel = {"value_iteration": "kernel VI"}.get(base["learner"]["method"], base["learner"]["method"])
    for g in gammas:
        at = {"cost.gamma": g}
        critic, bptt = _method("critic", g), _method("bptt", g)
        bptt_cfg = apply_overrides(base, {**at, "learner": bptt, "name": f"bptt_gamma{g:g}"})
        out += [
            (g, f"{kernel} (the config's probing)", apply_overrides(base, {**at, "name": f"kernel_gamma{g:g}"})),
            (g, f"{kernel} (critic's probing)", apply_overrides(base, {
                **at, "learner.exploration": critic["exploration"], "name": f"kernel_critic_probing_gamma{g:g}"})),
            (g, "critic: MLP Q + linear actor", apply_overrides(base, {
                **at, "learner": critic, "learner.max_iterations": critic_iterations, "name": f"critic_gamma{g:g}"})),
            (g, "BPTT, L-BFGS (knows the model)", bptt_cfg),
        ]
        if g < 0.5:
            out.append((g, "BPTT, Adam (knows the model)", apply_overrides(bptt_cfg, ADAM)))
        out.append((g, "K = 0 (no learning)", apply_overrides(base, {**at, "name": f"zero_gamma{g:g}"})))
    return [{"gamma": g, "label": label, "config": cfg} for g, label, cfg in out]


def _evaluate(problem, config: dict, K: torch.Tensor, K_star: torch.Tensor) -> dict:
    ev = config["evaluation"]
    windows = excited_windows(problem, EVAL_WINDOWS, seed=EVAL_SEED)
    ratio = cost_ratio(problem, K, K_star, windows, cost_horizon(problem.gamma))
    with torch.no_grad():
        rms = tracking_rms(rollout(problem, K, ev["steps"]).e, ev["tail"])
        rms_star = tracking_rms(rollout(problem, K_star, ev["steps"]).e, ev["tail"])
    return {"K_error": float((K - K_star).abs().max()), "excess_cost": float(ratio[0]) - 1.0,
            "tracking_rms": float(rms[0]), "tracking_rms_star": float(rms_star[0])}


def run_case(case: dict) -> dict:
    """Run one case (K = 0 when its label says so) and evaluate the gain it ends with."""
    config = case["config"]
    torch.manual_seed(config["seed"])
    problem = build_problem(config)
    truth = problem.ground_truth()
    row = {k: v for k, v in case.items() if k != "config"}
    if case["label"].startswith("K = 0"):
        return {**row, "method": "none", "transitions": 0, "wall_s": 0.0, "status": "-", "iterations": 0,
                "curve": [], **_evaluate(problem, config, torch.zeros_like(truth.K), truth.K)}
    learner = build_learner(config, problem)
    curve = [(int(learner.transitions[0]), float((learner.K - truth.K).abs().max()))]
    start = time.perf_counter()
    while not learner.done:
        learner.step()
        curve.append((int(learner.transitions[0]), float((learner.K - truth.K).abs().max())))
    wall = time.perf_counter() - start
    out = {**row, "method": config["learner"]["method"], "transitions": curve[-1][0], "wall_s": wall,
           "status": learner.status()[0], "iterations": int(learner.iterations[0]), "curve": curve,
           **_evaluate(problem, config, learner.K, truth.K)}
    if learner.evaluations is not None:
        out["evaluations"] = learner.evaluations
    return out


def _fmt(v: float, spec: str = ".2e") -> str:
    return "n/a" if v is None or not math.isfinite(v) else format(v, spec)


def table(results: list[dict]) -> str:
    lines = [("| gamma | method | transitions | wall time (s) | max\\|K - K*\\| | J(K)/J(K*) - 1 | "
              "tracking RMS (K*) | iterations | status |"), "|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for r in results:
        steps = f"{r['iterations']}" + (f" ({r['evaluations']} rollouts)" if "evaluations" in r else "")
        lines.append(f"| {r['gamma']:g} | {r['label']} | {r['transitions']:,} | {r['wall_s']:.1f} | "
                     f"{_fmt(r['K_error'])} | {_fmt(r['excess_cost'])} | {_fmt(r['tracking_rms'], '.4f')} "
                     f"({_fmt(r['tracking_rms_star'], '.4f')}) | {steps} | {r['status']} |")
    return "\n".join(lines)


@F._styled
def figure(results: list[dict]):
    """max|K - K*| against transitions, one panel per gamma, one legend below them."""
    gammas = sorted({r["gamma"] for r in results})
    fig, axes = F.subplots(1, len(gammas), figsize=(7.0, 4.2), sharey=True, layout="constrained",
                             squeeze=False, dpi=F.DPI)
    for ax, g in zip(axes[0], gammas):
        for i, r in enumerate(x for x in results if x["gamma"] == g):
            if not r["curve"]:
                ax.axhline(r["K_error"], color="0.5", ls=":", lw=1, label=r["label"])
                continue
            x, y = zip(*r["curve"])
            y = [max(v, 1e-13) if math.isfinite(v) else float("nan") for v in y]
            ax.plot(x, y, marker=F.MARKERS[i % 5], ms=2.5, lw=1.2, ls=F.STYLES[i % 4], label=r["label"])
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f"gamma = {g:g}")
        ax.set_xlabel("transitions (plant steps)")
        ax.grid(True, which="major", alpha=0.3)
    axes[0][0].set_ylabel("max|K - K*|")
    handles = {}
    for ax in axes[0]:
        for h, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, h)
    fig.legend(handles.values(), handles.keys(), loc="outside lower center", ncol=2)
    return fig


def _summary(results: list[dict]) -> list[str]:
    """Sentences read off the numbers."""
    out = []
    for g in sorted({r["gamma"] for r in results}):
        rows = {r["label"]: r for r in results if r["gamma"] == g}
        kernel = next(r for label, r in rows.items() if label.endswith("(critic's probing)"))
        critic = rows["critic: MLP Q + linear actor"]
        zero = rows["K = 0 (no learning)"]
        bp = rows["BPTT, L-BFGS (knows the model)"]
        out.append(
            f"- gamma {g:g}: {kernel['label'].split(' (')[0]} reached max|K - K*| = {_fmt(kernel['K_error'])} with "
            f"{kernel['transitions']:,} transitions ({kernel['wall_s']:.1f} s); the critic "
            f"{_fmt(critic['K_error'])} with {critic['transitions']:,} ({critic['wall_s']:.1f} s, "
            f"status {critic['status']}), against {_fmt(zero['K_error'])} for K = 0; its excess cost "
            f"{_fmt(critic['excess_cost'])} against {_fmt(zero['excess_cost'])} for K = 0 and "
            f"{_fmt(kernel['excess_cost'])} for {kernel['label'].split(' (')[0]}. BPTT (model known) reached "
            f"{_fmt(bp['K_error'])} in {bp['iterations']} L-BFGS steps, {bp.get('evaluations', 0)} "
            f"rollouts, {bp['transitions']:,} simulated plant steps ({bp['wall_s']:.1f} s).")
    return out


def compare(base: dict, out: str | Path, gammas=(0.009, 0.9), critic_iterations: int = 40, echo: bool = True,
            command: str = "torch-msql compare", base_name: str = "the preset paper") -> list[dict]:
    """Run every case of :func:`cases` and write the comparison into ``out``."""
    start = time.perf_counter()
    results = []
    for case in cases(base, gammas, critic_iterations):
        r = run_case(case)
        results.append(r)
        if echo:
            print(f"gamma {r['gamma']:<6g} {r['label']:34s} transitions {r['transitions']:>9,}  "
                  f"{r['wall_s']:7.1f} s  max|K-K*| {_fmt(r['K_error'])}  J/J*-1 {_fmt(r['excess_cost'])}  "
                  f"{r['status']}", flush=True)
    meta = {"critic_iterations": critic_iterations, "command": command, "base": base_name,
            "base_description": describe(base), "seconds": time.perf_counter() - start,
            "machine": f"{platform.machine()}, {torch.get_num_threads()} CPU threads, torch {torch.__version__}"}
    write(results, Path(out), meta)
    return results


def write(results: list[dict], out: Path, meta: dict) -> None:
    """comparison.png/.pdf, comparison.md and comparison.json from the results."""
    F.save(figure(results), out / "comparison.png")
    md = [
        TITLE, "",
        f"Produced by `{meta['command']}` in {meta['seconds']:.0f} s ({meta['machine']}). Base config: "
        f"{meta['base']}: {meta['base_description']}. Each row sets `cost.gamma`; the critic and BPTT rows "
        "replace the `learner` section with that of the presets `critic`/`bptt` (gamma < 0.5) or "
        "`critic_gamma09`/`bptt_gamma09` (shipped in torch_msql/studies/presets/, equal to configs/), the critic "
        f"run for {meta['critic_iterations']} iterations; \"critic's probing\" is the kernel learner with the "
        "critic's `learner.exploration`.", "",
        "- transitions: plant steps the learner took (kernel VI and critic: from `rollouts.collect`; "
        "BPTT: simulated through the known model, rollouts x horizon x windows).",
        "- wall time: the learning loop only, on the machine that ran it (timings are indicative).",
        f"- J(K)/J(K*) - 1: discounted cost from {EVAL_WINDOWS} consistent excited initial windows "
        f"(seed {EVAL_SEED}, no learner saw them), horizon with gamma^T <= 1e-12.",
        "- tracking RMS: noise-free rollout from x0 = 0 (the config's evaluation tail), in brackets the same for K*.",
        "- K* is the Riccati solution.", "",
        table(results), "",
        "![gain error against transitions](comparison.png) ([PDF](comparison.pdf))", "",
        "## Read off the table", "",
        *_summary(results), "",
    ]
    atomic_write_text(out / "comparison.md", "\n".join(md))
    atomic_write_json(out / "comparison.json", {**meta, "results": results})


def _parser():
    p = command_parser("torch-msql compare", __doc__.split("\n\n")[0], conflict_handler="resolve")
    # --out required, and --config with its default, in place of the shared ones
    p.add_argument("--out", "--run-dir", dest="out", metavar="DIR", required=True,
                   help="folder for comparison.md, .png, .pdf, .json (may be docs/)")
    p.add_argument("--config", metavar="FILE", default=None, help="base config (plant, reference, cost, kernel "
                   "learner); default: the shipped preset paper (configs/paper.yaml)")
    p.add_argument("--gammas", default="0.009,0.9", help="comma-separated discounts (default 0.009,0.9)")
    p.add_argument("--critic-iterations", type=int, default=40, help="iterations of the critic runs")
    p.add_argument("--replot", action="store_true", help="rewrite the figure and table from DIR's "
                   "comparison.json instead of running")
    return p


def _gammas(text: str) -> list[float]:
    try:
        values = [float(g) for g in text.split(",")]
    except ValueError:
        raise ConfigError(f"--gammas: {text!r} is not a comma-separated list of numbers") from None
    if not values or not all(0.0 < g <= 1.0 for g in values):
        raise ConfigError(f"--gammas: {text!r}: each discount must lie in (0, 1]")
    return values


def _compare(args, given: list[str]) -> int:
    """--config: the base config (plant, reference, cost, kernel learner), default the shipped preset
    paper (configs/paper.yaml); --set applies to the base."""
    if args.critic_iterations < 1:
        raise ConfigError(f"--critic-iterations: {args.critic_iterations} must be at least 1")
    gammas = _gammas(args.gammas)
    out = claim_outputs(args.out, "comparison.md", TITLE, OUTPUTS)
    if args.replot:
        if args.config or args.overrides:
            raise ConfigError("--replot rewrites the saved comparison; --config and --set do not apply to it")
        path = out / "comparison.json"
        if not path.is_file():
            raise ConfigError(f"--replot: {str(path)!r} does not exist; run the comparison first")
        saved = json.loads(path.read_text())
        write(saved["results"], out, {k: v for k, v in saved.items() if k != "results"})
        return 0
    base = config_or_preset(args, "paper")
    name = f"`{args.config}`" if args.config else "the preset `paper` (= configs/paper.yaml)"
    if args.overrides:
        name += " with " + ", ".join(f"`{o}`" for o in args.overrides)
    compare(base, out, gammas, args.critic_iterations, command=" ".join(["torch-msql compare", *given]),
            base_name=name)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``torch-msql compare``; the shared exit statuses (:mod:`torch_msql.run.exits`)."""
    given = sys.argv[1:] if argv is None else argv        # cited in comparison.md
    return run_main(lambda args: _compare(args, given), _parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
