"""The paper reproduced and its claims tested, from one command: figures and a Markdown report.

    torch-msql report --config configs/paper.yaml [--set KEY=VALUE ...] [--online-config configs/online.yaml]
                      [--out DIR] [--quick]

Every number in the report comes from a run made by this command (through
:func:`torch_msql.run.experiment.run_experiment`; each run's ``result.json`` is kept under the
work folder's ``runs/``), measured against the model-based optimum H*, K*. The sections, each a
function of :class:`Context` returning a :class:`Section` (its text, numbers and figures):

  (a) the paper's printed K*, H*, K3 beside ours (the paper's config only);  (b) Figs. 4-5:
  multistep against one-step, with Figs. 6 and 10;  Figs. 2, 3, 7, 8 on one trajectory; Fig. 9
  (the inverter only);  (c) gamma x method, and (c') the same on an open-loop
  unstable plant;  (d) every_step against the bias-free schedule;
  (e) the one-trajectory bursts schedule and its guard;  policy iteration's stabilizing start;
  (f) the load step (online mode; with --online-config or an online section);  (g) tracking:
  the lqt and servo formulations, and both gains after a load step without relearning.

A section that does not apply to the config says so in one line. ``--out DIR`` receives
``report.md``, ``report.json`` and ``figures/`` (PDF and 300-dpi PNG of each); it may be docs/,
where the files of an earlier report are replaced and nothing else is touched. The runs and
the TensorBoard images go into a fresh ``runs/report-<time>`` (which is also the output folder
when --out is not given). ``--quick`` runs a tiny budget (for the tests): its numbers are not
the report's.
"""

from __future__ import annotations

import json
import platform
import sys
import time
from pathlib import Path

import torch

from ... import figures as F
from ...run.config import load_config
from ...run.exits import command_parser, config_from_args, run_main
from ...run.rundir import atomic_write_json, atomic_write_text, new_run_dir
from ..outputs import claim_outputs
from .common import PAPER, QUICK, Budget, Context, Runner, Section, fmt, paper_mismatch
from .load_step import load_step
from .methods import method_table, unstable_method_table
from .paper import convergence, printed_numbers
from .refusal import refusal
from .schedules import bias, bursts
from .tracking import tracking
from .trajectory import ro_sweep, time_plots

__all__ = ["PAPER", "QUICK", "SECTIONS", "TITLE", "Budget", "Context", "Section", "build_report",
           "comparison_link", "main"]

SECTIONS = (printed_numbers, convergence, time_plots, ro_sweep, method_table, unstable_method_table, bias, bursts,
            refusal, load_step, tracking)
TITLE = "# torch_msql: "          # every report's first line starts so (how --out recognises one)
COMPARISON = "comparison.md"      # the baselines' study, linked when it sits beside the report


def _figure_order(title: str) -> tuple:
    """The paper's figures by number (Figs. 4-5 as 4), then this project's, in section order."""
    if title.startswith("Fig"):
        digits = "".join(ch if ch.isdigit() else " " for ch in title).split()
        return (0, int(digits[0]))
    return (1, 0)


def _at3(values: list):
    return values[2] if len(values) >= 3 else None


def summary(sections: dict[str, Section], budget: Budget, paper: bool) -> str:
    """What holds and what does not, read off the sections' numbers."""
    n = {k: s.numbers for k, s in sections.items() if s.skipped is None}
    lines = ["## What holds and what does not", ""]
    p = n.get("paper")
    if p:
        lines.append(f"- **K*, H* (section 4.2)**: K* to every printed digit: "
                     f"{'yes' if p['K_star_matches_printed'] else 'no'}; H* {p['H_star_entries_matching']}/"
                     f"{p['H_star_entries']} entries.")
    tr, table = n.get("trajectory"), n.get("table", {})
    if tr:
        share = tr["e_peak_after_learning"] / tr["r_peak_after_learning"] if tr["r_peak_after_learning"] else None
        claim = (f"Figs. 2-3 (the paper: y tracks r, the error is zero from {PAPER['error_zero_s']} s on)" if paper
                 else "Figs. 2-3 (tracking after learning)")
        verdict = "" if not paper or share is None else (" Reproduced (error within 5% of the reference peak)."
                                                         if share <= 0.05 else " Not reproduced.")
        star = table.get("methods", {}).get("multistep VI, beta 4", {}).get("tracking_rms_star")
        rms = "" if not star else (" Tracking RMS under K* (table (c)): " + ", ".join(
            f"{fmt(v, '{:.3g}')} at gamma {g:g}" for v, g in zip(star, table["gammas"])) + ".")
        lines.append(f"- **{claim}**: under the gain learned on one trajectory (max|K - K*| {tr['K_error']:.0e}) "
                     f"the largest |e| after learning is {tr['e_peak_after_learning']:.3g} against a reference "
                     f"peak of {tr['r_peak_after_learning']:.3g} ({fmt(share, '{:.0%}')}).{verdict}{rms}")
    f45 = sections.get("fig45")
    if f45 is not None and f45.skipped is None:
        curves = [v["dH"] for k, v in f45.numbers.items() if isinstance(v, dict)]
        if len(curves) >= 2 and len(curves[0]) >= 3 and len(curves[1]) >= 3:
            holds = "holds" if curves[0][2] < curves[1][2] else "does not hold"
            lines.append(f"- **Figs. 4-5 (the paper: multistep converges faster)**: {holds} here; max|H^(j+1) - "
                         f"H^j| at j = 3, multistep {curves[0][2]:.1e} against one-step {curves[1][2]:.1e}"
                         + (f" (paper {PAPER['dH3_multistep']:.2e} against {PAPER['dH3_one_step']:.2e})" if paper
                            else "")
                         + (f"; under every_step, multistep {fmt(_at3(curves[2]), '{:.1e}')}" if len(curves) > 2
                            else "") + ".")
    def its(r):
        return "/".join(f"{i}" if c else f">{i}" for i, c in zip(r["iterations"], r["converged"]))
    for key, what in (("table", "Multistep and the baselines** (table (c)"),
                      ("table_unstable", "On an open-loop unstable plant from K^0 = 0** (table (c')")):
        t = n.get(key, {})
        if t.get("methods") or t.get("refused"):
            lines.append(f"- **{what}, iterations to converge at gamma {'/'.join(f'{g:g}' for g in t['gammas'])}): "
                         + "; ".join([f"{k} {its(r)}" for k, r in t["methods"].items()]
                                     + [f"{k} refused" for k in t["refused"]]) + ".")
    ls = n.get("load_step")
    if ls:
        first = next(iter(ls.values()))
        lines.append(f"- **Adaptivity (Fig. 9, carried further)**: the load step is detected "
                     f"{fmt(first['detection_delay_samples'], '{}')} samples after it happens and re-learned "
                     f"without a model to max|K - K*(after)| {fmt(first['K_error_after'][0])} "
                     f"({fmt(first['recovery_s'], '{:.3f}')} s after the step).")
    skipped = [f"{k} ({s.skipped})" for k, s in sections.items() if s.skipped]
    if skipped:
        lines.append("- **Skipped**: " + "; ".join(skipped) + ".")
    return "\n".join(lines)


def comparison_link(out: Path) -> str | None:
    """The link to the baselines' study when it sits beside the report in ``out`` (the link is
    relative to report.md, so that is where it is looked for, not the current folder)."""
    if (Path(out) / COMPARISON).is_file():
        return f"Learned-critic and BPTT baselines: see [{COMPARISON}]({COMPARISON})."
    return None


def markdown(ctx: Context, sections: dict[str, Section], seconds: float, command: str, out: Path,
             work: Path) -> str:
    paper = paper_mismatch(ctx.config) is None
    title = "the paper reproduced, its claims tested" if paper else f"the paper's studies on `{ctx.config_path}`"
    head = [
        f"{TITLE}{title}\n\n"
        f"Generated by `{command}` in {seconds:.0f} s on {platform.machine()} with {torch.get_num_threads()} "
        f"CPU threads (torch {torch.__version__}), {ctx.config['dtype']}."
        + (" **Quick budget: these numbers are a smoke test, not the report.**" if ctx.budget.quick else "")
        + " Paper: Dong et al., *Mathematics* 2024, 12, 509. Every number below is measured by this command; "
        "the ground truth H*, K* is the discounted Riccati solution (SPEC sections 2-3); each run's "
        f"result.json is under `runs/` of the work folder (`{work.name}`).",
    ]
    link = comparison_link(out)
    if link:
        head.append(link)
    head.append(summary(sections, ctx.budget, paper))
    texts = [s.text for s in sections.values() if s.text]
    rows = sorted(((f.title, f.name, f.caption) for s in sections.values() for f in s.figures),
                  key=lambda row: _figure_order(row[0]))
    figs = ["## Figures", ""]
    for title_, name, caption in rows:
        figs += [f"**{title_}**: {caption} ([PDF](figures/{name}.pdf))", "", f"![{title_}](figures/{name}.png)", ""]
    return "\n\n".join(head + texts) + "\n\n" + "\n".join(figs)


def build_report(config: dict, out: Path, budget: Budget = Budget(), online_config: dict | None = None,
                 command: str = "torch-msql report", *, config_path: str = "the config",
                 online_path: str | None = None, work: Path | None = None) -> dict:
    """Run every section; write ``report.md``, ``report.json`` and ``figures/`` into ``out``, the
    runs and TensorBoard images into ``work`` (default ``out``); returns the numbers."""
    out = Path(out)
    work = out if work is None else Path(work)
    start = time.perf_counter()
    ctx = Context(config, config_path, budget, Runner(work / "runs"), online_config, online_path)
    sections = {}
    for section in SECTIONS:
        s = section(ctx)
        sections[s.key] = s
    paths = {}
    for s in sections.values():
        for f in s.figures:
            paths[f.name] = F.save(f.figure, out / "figures" / f"{f.name}.png")
    F.to_tensorboard(work / "tensorboard", {f"report/{k}": v for k, v in paths.items()})
    seconds = time.perf_counter() - start
    numbers = {"budget": {k: getattr(budget, k) for k in budget.__dataclass_fields__}, "seconds": seconds,
               "config": config_path, **{k: s.numbers if s.skipped is None else {"skipped": s.skipped}
                                          for k, s in sections.items()}}
    atomic_write_text(out / "report.md", markdown(ctx, sections, seconds, command, out, work))
    atomic_write_json(out / "report.json", json.loads(json.dumps(numbers, default=str)))
    return numbers


def _parser():
    p = command_parser("torch-msql report", __doc__.split("\n\n")[0])
    p.add_argument("--online-config", default=None,
                   help="config of the load step (section (f)); default: the config itself when it has "
                   "online.plant_after, else the section is skipped (--set applies to the config, not to this)")
    p.add_argument("--quick", action="store_true", help="a tiny budget (smoke test; not the report's numbers)")
    return p


def _report(args) -> int:
    """--config (required; configs/paper.yaml: the paper's) with --set applied; --out (may be docs/;
    default: the work folder runs/report-<time>) receives report.md, report.json and figures/."""
    config = config_from_args(args)
    config_path = " ".join([args.config] + [f"--set {o}" for o in args.overrides])   # as the text cites it
    online, online_path = None, None
    if args.online_config:
        online, online_path = load_config(args.online_config), args.online_config
    elif config["online"]["plant_after"] is not None:
        online, online_path = config, config_path
    if args.out:          # checked before anything runs
        claim_outputs(args.out, "report.md", TITLE, ("report.json", "figures/"))
    work = new_run_dir("report", "runs")
    out = Path(args.out) if args.out else work
    command = " ".join(["torch-msql report", "--config", config_path]
                       + (["--online-config", args.online_config] if args.online_config else [])
                       + (["--out", args.out] if args.out else []) + (["--quick"] if args.quick else []))
    numbers = build_report(config, out, QUICK if args.quick else Budget(), online, command,
                           config_path=config_path, online_path=online_path, work=work)
    print(f"report     {out / 'report.md'} ({numbers['seconds']:.0f} s); runs in {work}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``torch-msql report``; the shared exit statuses (:mod:`torch_msql.run.exits`)."""
    return run_main(_report, _parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
