"""Section (c): gamma x method on the same plant, data budget and probing; (c') the same table on
an open-loop unstable plant of its own (the preset ``hybrid_unstable``), from K^0 = 0."""

from __future__ import annotations

from collections import Counter

import numpy as np

from ... import figures as F
from ...errors import MsqlInputError
from ...run.build import build_problem
from ...system.evaluation import closed_loop_radius
from ..presets import load_preset
from .common import Context, Figure, Section, fmt, markdown_table, overrides_text, unit, variant

__all__ = ["METHODS", "UNSTABLE_PRESET", "method_table", "unstable_method_table"]

# label -> overrides of the report's config
METHODS = {
    "one-step VI (beta 0)": {"learner.method": "value_iteration", "learner.beta": 0.0},
    "multistep VI, beta 1": {"learner.method": "value_iteration", "learner.beta": 1.0},
    "multistep VI, beta 4": {"learner.method": "value_iteration", "learner.beta": 4.0},
    "policy iteration (Alg. 1)": {"learner.method": "policy_iteration"},
    "hybrid (VI, then PI)": {"learner.method": "hybrid"},
    "identify-then-design": {"learner.method": "identify"},
}
REFERENCE = "multistep VI, beta 4"     # the reading is taken where this one converged
UNSTABLE_PRESET = "hybrid_unstable"      # third order, eigenvalues 1.1, 0.7, 0.4; K^0 = 0


def _name(prefix: str, label: str) -> str:
    return prefix + label.split(" (")[0].replace(" ", "_").replace(",", "").replace("-", "_")


def method_table(ctx: Context) -> Section:
    """(c): every method on the report's config."""
    c = ctx.config
    ex = c["learner"]["exploration"]
    return _table(ctx, "table", None, "## (c) gamma x method: the same plant, data budget and probing",
                  f"Every method runs on `{ctx.config_path}` ({c['plant']['kind']} plant, {ex['signal']} probing of "
                  f"scale {ex['scale']:g}, {c['learner']['samples']} rows per iteration, {ex['schedule']} schedule; "
                  "policy iteration and identify-then-design use one-step rows, the hybrid N_j-step rows while an "
                  "episode is in value iteration and one-step rows after), K^0 from the config", "methods")


def unstable_method_table(ctx: Context) -> Section:
    """(c'): every method on an open-loop unstable plant from K^0 = 0 (whatever the report's config),
    where policy iteration is refused and value iteration is slow at high gamma."""
    base = load_preset(UNSTABLE_PRESET)
    p, ex = base["plant"], base["learner"]["exploration"]
    radius = max(abs(v) for v in np.linalg.eigvals(np.asarray(p["A"], dtype=float)))
    section = _table(ctx, "table_unstable", base, "## (c') gamma x method on an open-loop unstable plant",
                  f"The same methods on an open-loop unstable plant of its own (the preset `{UNSTABLE_PRESET}`, "
                  f"configs/{UNSTABLE_PRESET}.yaml: A = {_matrix(p['A'])}, B = {_matrix(p['B'])}, C = "
                  f"{_matrix(p['C'])}, spectral radius {radius:.3g}; {ex['signal']} probing of scale {ex['scale']:g}, "
                  f"{base['learner']['samples']} rows per iteration, {ex['schedule']} schedule; this section does not "
                  "use the report's config), from K^0 = 0, which does not stabilize the plant", "methods_unstable")
    gammas = list(ctx.budget.gammas)
    problem = build_problem(variant(ctx, "table_unstable_truth", {"cost.gamma": gammas}, base=base))
    radii = closed_loop_radius(problem, problem.ground_truth().K).tolist()
    section.numbers["closed_loop_radius_K_star"] = radii
    runs = section.numbers["methods"].values()
    grown = []
    for e, (g, r) in enumerate(zip(gammas, radii)):
        if r >= 1:
            statuses = Counter(v["status"][e] for v in runs)
            star = next((v["tracking_rms_star"][e] for v in runs), None)
            grown.append(f"at gamma {g:g} K* itself does not stabilize the plant, so the noise-free evaluation "
                         f"rollout grows under K* as under the learned K (tracking RMS under K* {_rms(star)} over "
                         f"{ctx.budget.eval_steps} samples; statuses there: "
                         + ", ".join(f"{k} {n}" for k, n in sorted(statuses.items())) + ")")
    section.text += (
        "\n\nUnder K* (the Riccati solution) the closed loop A - B K* has spectral radius "
        + ", ".join(f"{r:.3f} at gamma {g:g}" for g, r in zip(gammas, radii))
        + ". The discounted optimum guarantees only sqrt(gamma) (A - B K*) stable"
        + ("; " + "; ".join(grown) + "." if grown else ", and here K* stabilizes the plant at every gamma."))
    return section


def _matrix(rows) -> str:
    return "[" + "; ".join(", ".join(f"{v:g}" for v in row) for row in rows) + "]"


def _table(ctx: Context, key: str, base: dict | None, heading: str, setting: str, figure: str) -> Section:
    """Every method of METHODS on ``base`` (None: the report's config) at the budget's gammas."""
    b = ctx.budget
    gammas = list(b.gammas)
    common = {"cost.gamma": gammas, "learner.max_iterations": b.max_iterations}
    rows, numbers, refused = [], {}, {}
    for label, change in METHODS.items():
        try:
            run = ctx.run(variant(ctx, _name(key + "_", label), {**common, **change}, base=base))
        except MsqlInputError as exc:         # policy iteration from K^0 = 0 on an unstable plant
            refused[label] = str(exc)
            continue
        r = run.result
        numbers[label] = {k: r[k] for k in ("iterations", "converged", "transitions", "H_error", "K_error", "status")}
        numbers[label].update(tracking_rms=r["evaluation"]["tracking_rms"],
                              tracking_rms_star=r["evaluation"]["tracking_rms_star"], seconds=run.seconds,
                              history_H_error=[h["H_error"] for h in r["history"]])
        for e, g in enumerate(gammas):
            its = f"{r['iterations'][e]}" + ("" if r["converged"][e] else " (no)")
            rows.append([label, f"{g:g}", its, r["transitions"][e], fmt(r["H_error"][e]), fmt(r["K_error"][e]),
                         _rms(r["evaluation"]["tracking_rms"][e]), _rms(r["evaluation"]["tracking_rms_star"][e]),
                         r["status"][e]])
    c = ctx.config if base is None else base
    u = unit(c)
    rms = f"tracking RMS ({u})" if u else "tracking RMS"
    text = [
        heading, "",
        f"{setting}, at most {b.max_iterations} iterations, tol {c['learner']['tol']:g} (relative), with "
        f"{overrides_text(common)} and per method: "
        + "; ".join(f"{label}: {overrides_text(ch)}" for label, ch in METHODS.items())
        + f". The {len(gammas)} gammas are {len(gammas)} episodes of one batched run per method. *iterations*: to "
        "convergence ('(no)': not within the limit); *transitions*: plant steps simulated; errors against the "
        f"Riccati optimum; *{rms}*: noise-free rollout of {b.eval_steps} samples, last "
        f"{c['evaluation']['tail']:g} of it, learned K and K*.", "",
        markdown_table(["method", "gamma", "iterations", "transitions", "max\\|H - H*\\|", "max\\|K - K*\\|",
                        rms, f"{rms} under K*", "status"], rows), "",
    ]
    for label, msg in refused.items():
        text += [f"{label}: refused before it ran (CLI exit status 2):", "", f"> {msg}", ""]
    e = _reading_episode(numbers)
    figs = []
    if e is not None:
        text.append(_reading(numbers, gammas, e))
        g = gammas[e]
        curves = {label: [h[e] for h in v["history_H_error"]] for label, v in numbers.items()}
        figs.append(Figure(f"{figure}_gamma_{g:g}", "Methods", f"max|H - H*| per iteration at gamma {g:g} for "
                           f"each method of table {heading.split()[1]}.",
                           F.error_per_iteration_figure(curves, title=f"max|H - H*| per iteration at gamma {g:g}, "
                                                        "per method")))
    return Section(key, "\n".join(text), {"methods": numbers, "refused": refused, "gammas": gammas,
                                             "reading_gamma": None if e is None else gammas[e]}, figs)


def _rms(v) -> str:
    """Four decimals, or a power of ten where the rollout grew (a gain that does not stabilize)."""
    return fmt(v, "{:.4f}" if v is None or abs(v) < 1e3 else "{:.1e}")


def _reading_episode(numbers: dict) -> int | None:
    """The largest gamma at which the reference method converged."""
    ref = numbers.get(REFERENCE)
    done = [e for e, c in enumerate(ref["converged"]) if c] if ref else []
    return done[-1] if done else None


def _reading(numbers: dict, gammas: list, e: int) -> str:
    def cell(label):
        r = numbers[label]
        it = f"{r['iterations'][e]}" if r["converged"][e] else f"over {r['iterations'][e]}"
        return f"{label}: {it} iterations, {r['transitions'][e]} transitions"
    rms = [v["tracking_rms"][e] for v in numbers.values() if v["tracking_rms"][e] is not None]
    star = numbers[REFERENCE]["tracking_rms_star"][e]
    spread = max(abs(v - star) for v in rms) if rms and star is not None else None
    return (f"Reading at gamma {gammas[e]:g} (the largest at which {REFERENCE} converged): "
            + "; ".join(cell(k) for k in numbers) + f". The tracking RMS of every learned gain there is within "
            f"{fmt(spread, '{:.1e}')} of that of K* ({fmt(star, '{:.4f}')}), converged or not.")
