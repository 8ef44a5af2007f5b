"""Policy iteration needs a stabilizing start: shown on a plant of its own (open-loop unstable),
whatever the report's config."""

from __future__ import annotations

from ...errors import PlantError
from ...run.build import build_learner, build_problem
from ...system.evaluation import closed_loop_radius
from .common import Context, Section, fmt, variant

__all__ = ["UNSTABLE", "refusal"]

UNSTABLE = {
    "name": "unstable_pi", "seed": 0,
    "plant": {"kind": "state_space", "A": [[1.05, 0.1], [0.0, 0.7]], "B": [[0.0], [1.0]], "C": [[1.0, 0.0]]},
    "reference": {"kind": "sinusoid", "freq_hz": 50.0, "amplitude": 1.0, "phase": 0.0, "T": 1e-3},
    "cost": {"Q": 0.1, "R": 0.001, "gamma": 0.5},
    "learner": {"method": "policy_iteration", "exploration": {"signal": "gaussian", "scale": 0.1}},
}
# A stabilizing start a user might have: a model-based design of the same plant with these costs.
DESIGN = {"cost.gamma": 0.99, "cost.R": 1.0}


def _matrix(rows) -> str:
    return "[" + "; ".join(", ".join(f"{v:g}" for v in row) for row in rows) + "]"


def refusal(ctx: Context) -> Section:
    cfg = variant(ctx, "unstable_pi", base=UNSTABLE)
    try:
        build_learner(cfg, build_problem(cfg))
        message = None
    except PlantError as exc:
        message = str(exc)
    vi = ctx.run(variant(ctx, "unstable_vi", {"learner.method": "value_iteration"}, base=cfg)).result
    problem = build_problem(cfg)
    K0 = build_problem(variant(ctx, "unstable_design", DESIGN, base=cfg)).ground_truth().K
    radius_K0 = float(closed_loop_radius(problem, K0)[0])
    same_gamma = build_problem(variant(ctx, "unstable_r", {"cost.R": DESIGN["cost.R"]}, base=cfg))
    radius_star = float(closed_loop_radius(same_gamma, same_gamma.ground_truth().K)[0])
    pi = ctx.run(variant(ctx, "unstable_pi_stabilized", {"learner.initial_gain": K0[0].tolist()}, base=cfg)).result
    numbers = {"message": message, "vi": {k: vi[k][0] for k in ("iterations", "H_error", "status")},
               "pi_stabilized": {k: pi[k][0] for k in ("iterations", "H_error", "status")},
               "radius_K0": radius_K0, "radius_K_star_same_gamma": radius_star}
    p, g = UNSTABLE["plant"], UNSTABLE["cost"]["gamma"]
    text = [
        "## Policy iteration needs a stabilizing start", "",
        f"On an open-loop unstable plant of its own (A = {_matrix(p['A'])}, B = {_matrix(p['B'])}, C = "
        f"{_matrix(p['C'])}, gamma {g:g}; this section does not use the report's config) with K^0 = 0, "
        "`learner.method: policy_iteration` "
        + ("refuses before anything runs (CLI exit status 2):" if message else "**did not refuse** (a bug)."), "",
        *([f"> {message}", ""] if message else []),
        f"Value iteration on the same plant from K^0 = 0: {vi['iterations'][0]} iterations, max|H - H*| "
        f"{fmt(vi['H_error'][0])} ({vi['status'][0]}). Policy iteration from a stabilizing K^0 (a model-based "
        f"design of the same plant for gamma {DESIGN['cost.gamma']:g}, R = {DESIGN['cost.R']:g}; closed-loop "
        f"radius {radius_K0:.3f}): {pi['iterations'][0]} iterations, max|H - H*| {fmt(pi['H_error'][0])} "
        f"({pi['status'][0]}). The optimum of a discounted cost guarantees only sqrt(gamma) (A - B K) stable, not "
        f"A - B K: on this plant the optimal gain for R = {DESIGN['cost.R']:g} at gamma {g:g} gives a closed-loop "
        f"radius of {radius_star:.3f}" + (", so it would itself be refused as a start." if radius_star >= 1 else "."),
    ]
    return Section("refusal", "\n".join(text), numbers)
