"""Noise study: the excess cost J(K)/J(K*) - 1 a user pays for learning from noisy measurements,
against the noise level and against the rows per iteration, from real runs of the training
pipeline, written as docs/noise.md with its figures.

    torch-msql noise-study --out DIR [--full] [--config PATH ...] [--set KEY=VALUE ...]

For every (plant, method, rows per iteration) one batched run holds all noise levels times all
replicas as episodes (each episode draws its own noise), through :func:`run_experiment` exactly
as the command line runs it; the evaluation stays noise-free. The excess cost of each learned K
is exact from the model (:func:`torch_msql.system.policy_cost.excess_cost`: J(K)/J(K*) - 1 over
consistent windows excited at the reference's amplitude, as every run's result.json reports it).
Methods: value iteration (``learner.estimator`` iv, and lstsq beside it),
hybrid and policy iteration (iv), identify-then-design and the critic (a small budget). Default
plants: the paper's at gamma 0.9 and the open-loop unstable preset. A third part solves one
Bellman least squares from H* and K* (a policy-evaluation step whose noise-free fixed point is
H*) at growing rows, so its K error is the estimator's alone: the error-against-rows figure.
Writes ``noise.md``, ``noise.json`` and ``figures/noise_*.{png,pdf}`` into DIR (which may be
docs/: only the files of an earlier noise study are replaced).
"""

from __future__ import annotations

import math
import statistics
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import torch

from ..errors import ConfigError, PlantError
from ..run.build import build_learner, build_probing, build_problem
from ..run.config import apply_overrides, load_config
from ..run.exits import command_parser, run_main
from ..run.experiment import run_experiment
from ..run.rundir import atomic_write_json, atomic_write_text
from ..system.policy_cost import excess_cost as exact_excess_cost
from .describe import describe
from .outputs import claim_outputs
from .presets import load_preset

__all__ = ["TITLE", "METHODS", "PLANTS", "plant_config", "excess_cost", "sweep", "estimator_errors",
           "format_table", "main"]

TITLE = "# Noise against the excess cost"
# noise std in units of the reference amplitude (1 V in both plants)
LEVELS, FULL_LEVELS = (1e-6, 1e-4, 1e-3, 1e-2, 1e-1), (1e-6, 1e-5, 1e-4, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1)
ROWS, FULL_ROWS = (100, 1000), (100, 300, 1000, 3000, 10000)
ROWS_LEVEL = 1e-3                          # the noise level of the sweep over rows
ERROR_ROWS, FULL_ERROR_ROWS = (300, 1000, 3000), (300, 1000, 3000, 10000)
ERROR_LEVEL = 1e-2                         # the noise level of the estimator-error figure
DEFAULT_ROWS = 1000                        # rows per iteration of the sweep over noise levels
# method label -> overrides. The critic's budget is kept small (it is the slowest by far).
METHODS = {
    "value_iteration (iv)": {"learner.method": "value_iteration", "learner.estimator": "iv"},
    "value_iteration (lstsq)": {"learner.method": "value_iteration", "learner.estimator": "lstsq"},
    "hybrid (iv)": {"learner.method": "hybrid", "learner.estimator": "iv"},
    "policy_iteration (iv)": {"learner.method": "policy_iteration", "learner.estimator": "iv"},
    # identify re-fits on all rows so far: 5 iterations hold 5 times the rows
    "identify": {"learner.method": "identify", "learner.max_iterations": 5},
    "critic": {"learner.method": "critic", "learner.max_iterations": 3, "learner.critic.epochs": 20,
               "learner.critic.replay": 1},
}
# plant -> (preset, overrides, methods it skips: why)
PLANTS = {
    "paper_gamma09": ("paper", {"cost.gamma": 0.9, "learner.exploration.signal": "gaussian",
                                "learner.exploration.scale": 0.2, "learner.exploration.segment": 0}, {}),
    "unstable": ("unstable", {}, {"policy_iteration (iv)": "needs a stabilizing initial gain (K0 = 0 is not)"}),
}
MAX_ITERATIONS = 10
CLIP = 1e2                                 # excess costs plotted at most this (blown up: inf or huge)


def plant_config(name: str, overrides: list[str] | None = None) -> dict:
    """The resolved base config of a plant of :data:`PLANTS` (``--set`` overrides applied last)."""
    preset, own, _ = PLANTS[name]
    return apply_overrides(apply_overrides(load_preset(preset), {**own, "name": name}), overrides)


def excess_cost(config: dict, K: torch.Tensor) -> torch.Tensor:
    """``J(K)/J(K*) - 1 (batch,)`` of ``K (batch, m, nzp)`` on the noise-free plant of ``config``,
    exact from the model (inf where K is not finite or sqrt(gamma) times its radius is >= 1)."""
    problem = build_problem(config)
    truth = problem.ground_truth()
    m = problem.plant.ninputs
    return exact_excess_cost(problem, K, truth.K, truth.H[:, -m:, -m:])


def sweep(config: dict, label: str, method: str, levels, rows: int, replicas: int,
          max_iterations: int = MAX_ITERATIONS, seed: int = 0) -> list[dict]:
    """One batched run of ``method`` (a :data:`METHODS` label) at ``rows`` per iteration; a row
    of results per noise level (median and worst excess cost and K error, statuses)."""
    config = apply_overrides(config, {
        "learner.max_iterations": max_iterations, **METHODS[method],
        "name": f"noise-{label}", "seed": seed, "learner.samples": int(rows),
        "noise.measurement": [float(level) for level in levels for _ in range(replicas)],
        "logging.tensorboard": False, "logging.progress": "never"})
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        result = run_experiment(config, Path(tmp) / "run", echo=False)
        seconds = time.perf_counter() - start
    # the run's own exact excess cost (system/policy_cost, as excess_cost below); null: infinite
    excess = [math.inf if v is None else v for v in result["excess_cost"]]
    out = []
    for i, level in enumerate(levels):
        part = slice(i * replicas, (i + 1) * replicas)
        errors = [e if e is not None else math.inf for e in result["K_error"][part]]
        out.append({"plant": label, "method": method, "level": float(level), "rows": int(rows),
                    "replicas": replicas, "max_iterations": config["learner"]["max_iterations"],
                    "excess_median": statistics.median(excess[part]), "excess_max": max(excess[part]),
                    "K_error_median": statistics.median(errors),
                    "status": dict(Counter(result["status"][part])), "seconds": seconds})
    return out


def estimator_errors(config: dict, label: str, estimator: str, rows: int, level: float, replicas: int,
                     seed: int = 0, horizon: int = 1) -> dict:
    """Relative K error ``max|K - K*| / max|K*|`` of one Bellman solve of ``horizon`` steps
    (N_j) from H* and K* at ``rows`` rows and noise ``level``: the estimator's own error (its
    noise-free result is H*, to rounding)."""
    config = apply_overrides(config, {"learner.method": "value_iteration", "learner.estimator": estimator,
                                      "learner.beta": float(horizon - 1), "learner.samples": int(rows),
                                      "seed": seed, "noise.measurement": [float(level)] * replicas})
    problem = build_problem(config)
    truth = problem.ground_truth()
    learner = build_learner(config, problem, build_probing(config, problem))
    learner.H, learner.K = truth.H.clone(), truth.K.clone()
    learner.iteration = 0 if horizon == 1 else 1            # N_1 = 1 + floor(beta) = horizon
    learner.step()
    rel = ((learner.K - truth.K).abs().flatten(1).amax(-1) / truth.K.abs().flatten(1).amax(-1)).tolist()
    return {"plant": label, "estimator": estimator, "rows": int(rows), "level": level, "horizon": horizon,
            "median": statistics.median(rel), "errors": rel}


def _e(x: float) -> str:
    return "inf" if x == math.inf else f"{x:.1e}"


def format_table(rows: list[dict], by: str) -> str:
    """Median excess cost, one line per (plant, method), one column per ``by`` (level or rows)."""
    keys = sorted({r[by] for r in rows})
    lines = [f"| plant | method | {' | '.join(f'{k:g}' for k in keys)} | statuses |",
             "| --- | --- |" + " --- |" * (len(keys) + 1)]
    groups = {}
    for r in rows:
        groups.setdefault((r["plant"], r["method"]), {})[r[by]] = r
    for (plant, method), cells in groups.items():
        status = Counter()
        for r in cells.values():
            status.update(r["status"])
        values = " | ".join(_e(cells[k]["excess_median"]) + (f" ({_e(cells[k]['excess_max'])})" if k in cells
                                                              else "") if k in cells else "" for k in keys)
        lines.append(f"| {plant} | {method} | {values} | "
                     + ", ".join(f"{k} {v}" for k, v in sorted(status.items())) + " |")
    return "\n".join(lines)


def _figures(out: Path, by_level: list[dict], by_rows: list[dict], errors: list[dict]) -> list[str]:
    from .. import figures as fg   # matplotlib loads slowly
    names = []
    for key, rows, xlabel, name, title in (
            ("level", by_level, "measurement noise std / reference amplitude", "noise_excess",
             f"Excess cost against the noise level ({DEFAULT_ROWS} rows per iteration)"),
            ("rows", by_rows, "rows per iteration", "noise_rows",
             f"Excess cost against the rows per iteration (noise {ROWS_LEVEL:g})")):
        plants = list(dict.fromkeys(r["plant"] for r in rows))
        with fg.matplotlib.rc_context(fg.STYLE):
            fig, axes = fg.subplots(1, len(plants), figsize=fg.TALL, layout="constrained", squeeze=False)
            fig.suptitle(title)
            for ax, plant in zip(axes[0], plants):
                for i, method in enumerate(METHODS):        # one colour per method in every panel
                    pts = sorted((r[key], min(r["excess_median"], CLIP)) for r in rows
                                 if r["plant"] == plant and r["method"] == method)
                    if pts:
                        ax.loglog(*zip(*pts), marker=fg.MARKERS[i % 5], ms=3, lw=1.2, ls=fg.STYLES[i % 4],
                                  color=fg.COLORS[i % 10], label=method)
                ax.axhline(1e-2, color="0.5", lw=0.8, ls=":")
                ax.set_ylim(top=CLIP * 10)
                ax.set_title(plant)
                ax.xaxis.set_minor_formatter(fg.matplotlib.ticker.NullFormatter())
                ax.set_xlabel(xlabel)
                ax.set_ylabel(f"median J(K)/J(K*) - 1 (clipped at {CLIP:g})")
            handles, labels = {}, []
            for ax in axes[0]:
                for h, lab in zip(*ax.get_legend_handles_labels()):
                    handles.setdefault(lab, h)
            labels = list(handles)
            handles = [handles[lab] for lab in labels]
            fig.legend(handles, labels, loc="outside lower center", ncol=3)
            fg.save(fig, out / "figures" / name)
        names.append(name)
    plants = list(dict.fromkeys(r["plant"] for r in errors))
    with fg.matplotlib.rc_context(fg.STYLE):
        fig, axes = fg.subplots(1, len(plants), figsize=fg.TALL, layout="constrained", squeeze=False)
        fig.suptitle(f"One Bellman solve from H*, K*: K error against rows (noise {ERROR_LEVEL:g})")
        for ax, plant in zip(axes[0], plants):
            for i, est in enumerate(("lstsq", "iv")):
                pts = sorted((r["rows"], r["median"]) for r in errors if r["plant"] == plant and r["estimator"] == est)
                ax.loglog(*zip(*pts), marker=fg.MARKERS[i], ms=3, lw=1.2, color=fg.COLORS[i], label=f"estimator {est}")
                if est == "iv":
                    x0, y0 = pts[0]
                    xs = [p[0] for p in pts]
                    ax.loglog(xs, [y0 * math.sqrt(x0 / x) for x in xs], color="0.4", lw=0.9, ls="--",
                              label="1/sqrt(rows) through iv's first point")
            ax.set_title(plant)
            ax.xaxis.set_minor_formatter(fg.matplotlib.ticker.NullFormatter())
            ax.set_xlabel("rows")
            ax.set_ylabel("median max|K - K*| / max|K*|")
        handles, labels = axes[0][0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside lower center", ncol=3)
        fg.save(fig, out / "figures" / "noise_error_rows")
    return names + ["noise_error_rows"]


OUTPUTS = ("noise.json",) + tuple(f"figures/{n}.{ext}" for n in ("noise_excess", "noise_rows", "noise_error_rows")
                                  for ext in ("png", "pdf"))

HEADER = """{title}

Produced by

    {command}

in {seconds:.0f} s ({threads} CPU threads, torch {torch}). Measurement noise: Gaussian, std given in
units of the reference amplitude (1 V here), on every measured y of the learner's data only; the
evaluation and the model-based K* are noise-free. The figure of merit is the excess discounted cost
J(K)/J(K*) - 1 of the learned gain, exact from the model (`torch_msql.system.policy_cost`, the
initial-state distribution of result.json's `policy_cost`); inf: the gain blows the cost up.
Each cell: the median over {replicas}
episodes with their own noise draws (the worst in brackets), all of one (plant, method, rows) in one
batched run of the training pipeline (`run_experiment`), seed 0, at most {iterations} iterations
(identify: 5, on all rows so far; the critic: 3 of 20 epochs). Statuses are those the runs
report, summed over the row. The configs (rows per iteration: as each section says):

{configs}

How to read it: `value_iteration (iv)` and `hybrid (iv)` estimate with instrumental variables
(`learner.estimator: iv`, consistent under noise), `value_iteration (lstsq)` with least squares.
Where the hybrid's row equals value iteration's, its data-side admissibility test never passed
on the noisy data, so it never switched to policy iteration; `not_admissible` in policy iteration
is the same test failing on noise. `diverged` and blown-up costs come from the early iterations
of value iteration from H^0 = 0, where Huu is about R while the noise moves H_u,zp. The last
section isolates the estimator: there least squares keeps its bias as the rows grow on the
paper's plant, and the instrumental-variable error falls.

"""


def _parser():
    p = command_parser("torch-msql noise-study", __doc__.split("\n\n")[0], conflict_handler="resolve")
    p.add_argument("--out", "--run-dir", dest="out", metavar="DIR", required=True,
                   help="folder for noise.md, noise.json and figures/ (may be docs/)")
    p.add_argument("--config", action="append", default=None, metavar="FILE",
                   help="a config to study (repeatable) in place of the default plants; the --set overrides apply")
    p.add_argument("--full", action="store_true", help="the full grid (more levels, rows up to 10^4, 5 replicas)")
    p.add_argument("--replicas", type=int, default=None, help="episodes per cell (default 2, --full 5)")
    p.add_argument("--levels", default=None, help="noise levels, comma separated (default: "
                   + ",".join(f"{x:g}" for x in LEVELS) + ")")
    p.add_argument("--rows", default=None, help="rows per iteration of the sweep over rows (default: "
                   + ",".join(str(x) for x in ROWS) + ")")
    p.add_argument("--error-rows", default=None, help="rows of the estimator-error part (default: "
                   + ",".join(str(x) for x in ERROR_ROWS) + ")")
    p.add_argument("--methods", default=None, help="comma separated, of: " + ", ".join(METHODS))
    p.add_argument("--kinds", default="measurement", help="noise kinds (measurement only)")
    p.add_argument("--max-iterations", type=int, default=MAX_ITERATIONS)
    return p


def _numbers(text: str, what: str, kind=float) -> list:
    try:
        values = [kind(x) for x in text.split(",")]
    except ValueError:
        raise ConfigError(f"--{what}: {text!r} is not a comma-separated list of numbers") from None
    if any(v < 0 for v in values) or (kind is int and any(v < 1 for v in values)):
        raise ConfigError(f"--{what}: {text!r}: every value must be {'at least 1' if kind is int else '>= 0'}")
    return values


def _noise_study(args, given: list[str]) -> int:
    """What the options ask for (see the module doc)."""
    if args.kinds != "measurement":
        raise ConfigError(f"--kinds: {args.kinds!r}: this study varies measurement noise only")
    levels = _numbers(args.levels, "levels") if args.levels else list(FULL_LEVELS if args.full else LEVELS)
    rows_list = _numbers(args.rows, "rows", int) if args.rows else list(FULL_ROWS if args.full else ROWS)
    error_rows = (_numbers(args.error_rows, "error-rows", int) if args.error_rows else
                  list(FULL_ERROR_ROWS if args.full else ERROR_ROWS))
    methods = args.methods.split(",") if args.methods else list(METHODS)
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ConfigError(f"--methods: {bad[0]!r} is not one of: " + ", ".join(METHODS))
    replicas = args.replicas or (5 if args.full else 2)
    if replicas < 1 or args.max_iterations < 1:
        raise ConfigError("--replicas and --max-iterations must be at least 1")
    out = claim_outputs(args.out, "noise.md", TITLE, OUTPUTS)
    if args.config:
        plants = [(load_config(path)["name"], apply_overrides(load_config(path), args.overrides), {})
                  for path in args.config]
    else:
        plants = [(name, plant_config(name, args.overrides), PLANTS[name][2]) for name in PLANTS]
    start = time.perf_counter()
    by_level, by_rows, errors, described = [], [], [], []
    for label, config, skip in plants:
        described.append(f"- `{label}`: {describe(apply_overrides(config, {'learner.samples': DEFAULT_ROWS}))}"
                         + "".join(f"; `--set {o}`" for o in args.overrides)
                         + "".join(f"; {m} skipped: {why}" for m, why in skip.items() if m in methods) + ".")
        for method in (m for m in methods if m not in skip):
            try:
                part = sweep(config, label, method, levels, DEFAULT_ROWS, replicas, args.max_iterations)
            except PlantError as exc:                # policy iteration from a K0 that does not stabilize
                described[-1] = described[-1][:-1] + f"; {method} refused: {exc}."
                continue
            by_level += part
            by_rows += [r for r in part if r["level"] == ROWS_LEVEL]
            for rows in (r for r in rows_list if r != DEFAULT_ROWS or ROWS_LEVEL not in levels):
                by_rows += sweep(config, label, method, [ROWS_LEVEL], rows, replicas, args.max_iterations)
            print(f"{label} {method}: {time.perf_counter() - start:.0f} s", flush=True)
        for est in ("lstsq", "iv"):
            for rows in error_rows:
                errors.append(estimator_errors(config, label, est, rows, ERROR_LEVEL, max(replicas, 3)))
    figures = _figures(out, by_level, by_rows, errors)
    seconds = time.perf_counter() - start
    text = HEADER.format(title=TITLE, replicas=replicas, command=" ".join(["torch-msql noise-study", *given]),
                         seconds=seconds, threads=torch.get_num_threads(), torch=torch.__version__,
                         iterations=args.max_iterations, configs="\n".join(described))
    err_lines = ["| plant | estimator | " + " | ".join(str(r) for r in sorted({e["rows"] for e in errors})) + " |",
                 "| --- | --- |" + " --- |" * len({e["rows"] for e in errors})]
    for plant in dict.fromkeys(e["plant"] for e in errors):
        for est in ("lstsq", "iv"):
            cells = sorted((e["rows"], e["median"]) for e in errors if e["plant"] == plant and e["estimator"] == est)
            err_lines.append(f"| {plant} | {est} | " + " | ".join(_e(v) for _, v in cells) + " |")
    body = (f"## Excess cost against the noise level ({DEFAULT_ROWS} rows per iteration)\n\n"
            + format_table(by_level, "level") + "\n\n![excess cost against noise](figures/noise_excess.png)\n\n"
            + f"## Excess cost against the rows per iteration (noise {ROWS_LEVEL:g})\n\n"
            + format_table(by_rows, "rows") + "\n\n![excess cost against rows](figures/noise_rows.png)\n\n"
            + f"## The estimator alone: one Bellman solve from H*, K* (noise {ERROR_LEVEL:g})\n\n"
            + "Median relative K error max|K - K*| / max|K*| over the replicas after one value-iteration "
            + "step (beta 0) from H* and K*, whose noise-free result is H* itself; columns: rows.\n\n"
            + "\n".join(err_lines) + "\n\n![K error against rows](figures/noise_error_rows.png)\n")
    atomic_write_text(out / "noise.md", text + body)
    atomic_write_json(out / "noise.json", {"seconds": seconds, "by_level": by_level, "by_rows": by_rows,
                                           "estimator_errors": errors, "figures": figures})
    print(f"wrote {out / 'noise.md'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``torch-msql noise-study``; the shared exit statuses (:mod:`torch_msql.run.exits`)."""
    given = sys.argv[1:] if argv is None else argv        # cited in noise.md
    return run_main(lambda args: _noise_study(args, given), _parser().parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
