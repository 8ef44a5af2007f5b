"""What every section of the report shares: the budget, the runs (memoised, so that a section
may reuse another's experiment without depending on the order they run in), the paper's
printed numbers and the table and number formatting."""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ...run.build import build_problem, initial_guess
from ...run.config import apply_overrides
from ...run.plant_kinds import PLANT_KINDS, config_period
from ...run.experiment import run_experiment

__all__ = ["Budget", "QUICK", "PAPER", "PAPER_SETTING", "Context", "Figure", "Run", "Runner", "Section",
           "fmt", "half_ulp", "log", "markdown_table", "overrides_text", "paper_mismatch", "period", "skip",
           "printed_match", "unit", "variant"]

# The paper's printed numbers (paper.txt, section 4.2), as printed: the digits set the precision.
PAPER = {
    "K_star": "0.0377 0.0219 0.1879 -0.1472 -0.1163 -0.0111",
    "K3": "0.03769 0.02188 0.1879 -0.1472 -0.1163 -0.01107",
    "H_star": """0.001758 0.001603 0.02056 -0.01079 -0.01316 -0.0008375 3.828e-5
                 0.001603 0.001473 0.01897 -0.009919 -0.01215 -0.00077 2.221e-5
                 0.02056 0.01897 0.2449 -0.1277 -0.1569 -0.009916 0.0001909
                 -0.01079 -0.009919 -0.1277 0.06677 0.08181 0.005183 -0.0001495
                 -0.01316 -0.01215 -0.1569 0.08181 0.1005 0.006352 -0.0001181
                 -0.0008375 -0.00077 -0.009916 0.005183 0.006352 0.0004024 -1.125e-5
                 3.828e-5 2.221e-5 0.0001909 -0.0001495 -0.0001181 -1.125e-5 0.001016""",
    "dH3_multistep": 9.01e-7, "dH3_one_step": 4.12e-5, "probing_end_s": 0.0091, "error_zero_s": 0.012,
}
# The experiment those numbers belong to (section 4): the printed K*, H*, K3 and Figs. 4-5 are
# compared only when the report's config is this one.
PAPER_SETTING = {"plant.kind": "ups_inverter", "plant.Lf": 3.56e-3, "plant.Cf": 9.92e-6, "plant.r": 0.4,
                 "plant.Ro": 50.0, "plant.T": 1e-4, "reference.kind": "sinusoid", "reference.freq_hz": 50.0,
                 "cost.Q": 0.1, "cost.R": 0.001, "cost.gamma": 0.009, "learner.window": 2}


@dataclass(frozen=True)
class Budget:
    """How much each section runs (the report's defaults; QUICK for the tests)."""

    gammas: tuple = (0.009, 0.5, 0.9, 0.99)
    max_iterations: int = 60            # the gamma x method table and the bursts runs
    bias_multiples: tuple = (1, 4, 16)  # table (d): rows per iteration, in multiples of the config's
    bias_iterations: int = 40
    ro: tuple = tuple(float(r) for r in range(40, 61))
    eval_steps: int = 2000
    online_steps: tuple | None = None   # (steps, step_at); None: the online config's
    bursts: bool = True                 # all four bursts variants (False: the last only)
    run_on_s: float = 0.06              # Figs. 2, 3, 7, 8: the learned policy alone after learning
    run_on_samples: int = 600           # the same for a plant without a sampling period
    online_gammas: tuple | None = None  # the load step at these gammas; None: the config's and 0.5
    quick: bool = False


QUICK = Budget(gammas=(0.009, 0.5), max_iterations=8, bias_multiples=(1,), bias_iterations=5,
               ro=(40.0, 60.0), eval_steps=200, online_steps=(2400, 1300), bursts=False, run_on_s=0.01,
               run_on_samples=100, online_gammas=(0.009,), quick=True)


@dataclass
class Run:
    """One run through run_experiment, with per-iteration K and dH kept."""

    result: dict
    K_history: list = field(default_factory=list)      # (batch, m, nzp) per iteration, K^0 first
    dH_fro: list = field(default_factory=list)         # Frobenius norm of H^(j+1) - H^j, (batch,) each
    seconds: float = 0.0


class Runner:
    """Runs configs through :func:`run_experiment` into ``runs_dir/<name>``; the same experiment
    asked for twice (under any name) runs once."""

    def __init__(self, runs_dir: Path):
        self.runs_dir = Path(runs_dir)
        self._cache: dict[str, Run] = {}

    def __call__(self, config: dict) -> Run:
        key = repr({k: v for k, v in config.items() if k != "name"})
        if key in self._cache:
            return self._cache[key]
        start = time.perf_counter()
        problem = build_problem(config)
        H0, K0 = initial_guess(config, problem)
        like = dict(dtype=torch.float64)
        prev = {"H": torch.zeros(problem.batch, problem.nz, problem.nz, **like) if H0 is None else H0.double(),
                "K0": torch.zeros(problem.batch, problem.plant.ninputs, problem.nzp, **like) if K0 is None
                else K0.double().cpu()}
        rec = Run(result={})

        def on_iteration(learner, record):
            if not rec.K_history:
                rec.K_history.append(prev["K0"])
            rec.K_history.append(learner.K.detach().cpu().double().clone())
            H = learner.H.detach().cpu().double()
            rec.dH_fro.append((H - prev["H"].cpu()).flatten(1).norm(dim=-1).tolist())
            prev["H"] = H.clone()

        rec.result = run_experiment(config, self.runs_dir / config["name"], echo=False, on_iteration=on_iteration)
        rec.seconds = time.perf_counter() - start
        log(f"{config['name']}: {rec.seconds:.1f} s, iterations {rec.result['iterations']}")
        self._cache[key] = rec
        return rec


@dataclass(frozen=True)
class Context:
    """What a section may read: the resolved config (and its path, for the text), the budget,
    the runner, and the online (load step) config if any."""

    config: dict
    config_path: str
    budget: Budget
    run: Runner
    online: dict | None = None
    online_path: str | None = None


@dataclass
class Figure:
    name: str          # file name without suffix
    title: str         # the report's label ("Fig. 2")
    caption: str
    figure: object     # a matplotlib Figure


@dataclass
class Section:
    """What a section returns: its Markdown (heading included), its numbers for report.json and
    its figures; ``skipped`` says in one line why it does not apply (then text is that line)."""

    key: str
    text: str
    numbers: dict = field(default_factory=dict)
    figures: list[Figure] = field(default_factory=list)
    skipped: str | None = None


def skip(key: str, heading: str, reason: str) -> Section:
    return Section(key, f"{heading}\n\nSkipped: {reason}.", skipped=reason)


def variant(ctx: Context, name: str, overrides: dict | None = None, base: dict | None = None) -> dict:
    """``base`` (default: the report's config) with dotted-key ``overrides``, the budget's
    evaluation length, no TensorBoard and no progress bar, named ``name``."""
    fixed = {"name": name, "logging.tensorboard": False, "logging.progress": "never",
             "evaluation.steps": ctx.budget.eval_steps}
    return apply_overrides(ctx.config if base is None else base, {**fixed, **(overrides or {})})


def overrides_text(overrides: dict) -> str:
    """``{"learner.beta": 0.0}`` -> "`learner.beta=0.0`" (how a row differs from the config)."""
    return ", ".join(f"`{k}={v}`" for k, v in overrides.items()) or "none"


def _value(config: dict, dotted: str):
    node = config
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def paper_mismatch(config: dict) -> str | None:
    """None when ``config`` is the paper's experiment, else the first key that differs."""
    for key, want in PAPER_SETTING.items():
        have = _value(config, key)
        same = have == want if isinstance(want, str) else (
            have is not None and np.asarray(have, dtype=float).size == 1
            and math.isclose(float(np.asarray(have, dtype=float).reshape(-1)[0]), want, rel_tol=1e-12))
        if not same:
            return f"the config is not the paper's experiment ({key} is {have!r}, the paper's is {want!r})"
    return None


def period(config: dict) -> float | None:
    """The sampling period in seconds, or None when the config gives none."""
    return config_period(config)


def unit(config: dict) -> str:
    """The unit of the outputs and inputs: volts for the inverter, none given otherwise."""
    kind = PLANT_KINDS.get(config["plant"]["kind"])
    return kind.unit if kind is not None else ""


def fmt(v, spec: str = "{:.2e}") -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else spec.format(v)


def half_ulp(printed: str) -> float:
    """Half a unit in the last printed digit of ``printed`` ('0.00077' -> 5e-6)."""
    mantissa, _, exponent = printed.lower().partition("e")
    decimals = len(mantissa.split(".")[1]) if "." in mantissa else 0
    return 0.5 * 10.0 ** (-decimals) * 10.0 ** (int(exponent) if exponent else 0)


def printed_match(ours: np.ndarray, printed: list[str]) -> np.ndarray:
    """Per entry: does ours round to the printed value (|ours - printed| <= half an ulp)?"""
    values = np.array([float(p) for p in printed])
    tol = np.array([half_ulp(p) for p in printed]) * (1 + 1e-9)
    return np.abs(ours.reshape(-1) - values) <= tol


def markdown_table(header: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def log(msg: str) -> None:
    print(f"[report] {msg}", file=sys.stderr, flush=True)
