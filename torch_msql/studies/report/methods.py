"""Section (c): gamma x method on the same plant, data budget and probing."""

from __future__ import annotations

from ... import figures as F
from ...errors import MsqlInputError
from .common import Context, Figure, Section, fmt, markdown_table, overrides_text, unit, variant

__all__ = ["METHODS", "method_table"]

# label -> overrides of the report's config
METHODS = {
    "one-step VI (beta 0)": {"learner.method": "value_iteration", "learner.beta": 0.0},
    "multistep VI, beta 1": {"learner.method": "value_iteration", "learner.beta": 1.0},
    "multistep VI, beta 4": {"learner.method": "value_iteration", "learner.beta": 4.0},
    "policy iteration (Alg. 1)": {"learner.method": "policy_iteration"},
    "identify-then-design": {"learner.method": "identify"},
}
REFERENCE = "multistep VI, beta 4"     # the reading is taken where this one converged


def _name(label: str) -> str:
    return "table_" + label.split(" (")[0].replace(" ", "_").replace(",", "").replace("-", "_")


def method_table(ctx: Context) -> Section:
    b = ctx.budget
    gammas = list(b.gammas)
    common = {"cost.gamma": gammas, "learner.max_iterations": b.max_iterations}
    rows, numbers, refused = [], {}, {}
    for label, change in METHODS.items():
        try:
            run = ctx.run(variant(ctx, _name(label), {**common, **change}))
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
                         fmt(r["evaluation"]["tracking_rms"][e], "{:.4f}"),
                         fmt(r["evaluation"]["tracking_rms_star"][e], "{:.4f}"), r["status"][e]])
    c = ctx.config
    ex = c["learner"]["exploration"]
    u = unit(c)
    rms = f"tracking RMS ({u})" if u else "tracking RMS"
    text = [
        "## (c) gamma x method: the same plant, data budget and probing", "",
        f"Every method runs on `{ctx.config_path}` ({c['plant']['kind']} plant, {ex['signal']} probing of scale "
        f"{ex['scale']:g}, {c['learner']['samples']} rows per iteration, {ex['schedule']} schedule; policy "
        f"iteration and identify-then-design use one-step rows), K^0 from the config, at most {b.max_iterations} "
        f"iterations, tol {c['learner']['tol']:g} (relative), with {overrides_text(common)} and per method: "
        + "; ".join(f"{label}: {overrides_text(ch)}" for label, ch in METHODS.items())
        + f". The {len(gammas)} gammas are {len(gammas)} episodes of one batched run per method. *iterations*: to "
        "convergence ('(no)': not within the limit); *transitions*: plant steps simulated; errors against the "
        f"Riccati optimum; *{rms}*: noise-free rollout of {b.eval_steps} samples, last "
        f"{c['evaluation']['tail']:g} of it, learned K and K*.", "",
        markdown_table(["method", "gamma", "iterations", "transitions", "max\\|H - H*\\|", "max\\|K - K*\\|",
                        rms, f"{rms} under K*", "status"], rows), "",
    ]
    text += [f"{label}: refused before it ran: {msg}" for label, msg in refused.items()]
    e = _reading_episode(numbers)
    figs = []
    if e is not None:
        text.append(_reading(numbers, gammas, e))
        g = gammas[e]
        curves = {label: [h[e] for h in v["history_H_error"]] for label, v in numbers.items()}
        figs.append(Figure(f"methods_gamma_{g:g}", "Methods", f"max|H - H*| per iteration at gamma {g:g} for "
                           "each method of table (c).",
                           F.error_per_iteration_figure(curves, title=f"max|H - H*| per iteration at gamma {g:g}, "
                                                        "per method")))
    return Section("table", "\n".join(text), {"methods": numbers, "refused": refused, "gammas": gammas,
                                             "reading_gamma": None if e is None else gammas[e]}, figs)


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
