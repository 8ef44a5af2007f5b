"""The printed summary of a run. The excess cost is J(K)/J(K*) - 1 (``inf``: the learned loop's
discounted cost is infinite, sqrt(gamma) rho >= 1; result.json writes it null)."""

from __future__ import annotations

import math
from collections import Counter

from ..system.tracking import LQT_TRACKS

__all__ = ["format_summary"]

MAX_FLAGGED = 5          # episodes whose status message is printed


def _stats(values, keep_inf: bool = False) -> tuple[float, float, float]:
    """min, median, max of the finite values (``keep_inf``: +inf counts too); NaN (printed n/a)
    for none (or no list: no truth)."""
    finite = sorted(v for v in values or [] if v is not None and (math.isfinite(v) or keep_inf and v == math.inf))
    if not finite:
        return (math.nan,) * 3
    mid = len(finite) // 2
    median = finite[mid] if len(finite) % 2 else 0.5 * (finite[mid - 1] + finite[mid])
    return finite[0], median, finite[-1]


def _inf(values):
    """JSON's null for an infinite ratio back to inf."""
    return [math.inf if v is None else v for v in values]


def _tracking_note(result: dict) -> list[str]:
    """Under lqt, one line where K* itself does not track (steady-state RMS(e)/RMS(r) > LQT_TRACKS)."""
    ratios = [v for v in ((result.get("tracking") or {}).get("ratio_star") or []) if v is not None]
    if result.get("formulation", "lqt") != "lqt" or not ratios or max(ratios) <= LQT_TRACKS:
        return []
    return ["", f"note: the discounted optimum K* does not track at these weights (steady-state RMS(e)/RMS(r) "
            f"up to {max(ratios):.3g} > {LQT_TRACKS:g}): set cost.formulation: servo (cost.gamma: 1) for exact "
            "tracking, or raise cost.gamma and cost.Q / cost.R"]


def _relative_K_error(result: dict) -> list | None:
    """max|K - K*| / max|K*| per episode (TensorBoard's error/K_rel), None without K*."""
    if result.get("K_star") is None or result.get("K_error") is None:
        return None

    def size(M):
        return max((size(v) for v in M), default=0.0) if isinstance(M, list) else abs(M) if M is not None else 0.0
    return [None if e is None or size(Ks) == 0 else e / size(Ks) for e, Ks in zip(result["K_error"], result["K_star"])]


# What the printed wall time covers, by schedule (fit: "recorded"); start-up is never in it.
WALL_TIME = {"recorded": "reading the log, learning and evaluation"}


def format_summary(result: dict, run_dir) -> str:
    """A small fixed-width table: one row per figure, min / median / max over episodes."""
    n = result["episodes"]
    rows = [
        ("max|H - H*|", result["H_error"], "{:.3e}"),
        ("max|K - K*|", result["K_error"], "{:.3e}"),
        *([("max|K - K*| / max|K*|", _relative_K_error(result), "{:.3e}")] if _relative_K_error(result) else []),
        *([("excess cost J(K)/J(K*)-1", [math.inf if v is None else v for v in result["excess_cost"]],
            "{:.3e}")] if result.get("excess_cost") is not None else []),
        *([("  ... determined part of H", result["H_error_determined"], "{:.3e}")]
          if result.get("H_error_determined") and result["H_error_determined"] != result["H_error"] else []),
        ("iterations", result["iterations"], "{:.0f}"),
        ("transitions / episode", result["transitions"], "{:.0f}"),
        *([("switch to PI at iteration", [d["switched_at"] or math.nan for d in result["status_detail"]], "{:.0f}")]
          if result.get("status_detail") and "switched_at" in result["status_detail"][0] else []),
        ("tracking RMS, learned K", result["evaluation"]["tracking_rms"], "{:.4e}"),
        ("tracking RMS, K*", result["evaluation"]["tracking_rms_star"], "{:.4e}"),
        *([("RMS(e)/RMS(r), learned K", _inf(result["tracking"]["ratio"]), "{:.3e}"),
           ("RMS(e)/RMS(r), K*", _inf(result["tracking"]["ratio_star"]), "{:.3e}")]
          if result.get("tracking") and result["tracking"]["ratio_star"] is not None else []),
        *([("closed-loop radius, K", result["closed_loop_radius"]["learned"], "{:.4f}"),
           ("closed-loop radius, K*", result["closed_loop_radius"]["optimal"], "{:.4f}")]
          if result.get("closed_loop_radius") else []),
    ]
    status = Counter(result["status"])
    lines = [
        f"run        {run_dir}",
        f"method     {result['method']} (schedule {result['schedule']}), {n} episode(s), "
        f"{sum(result['converged'])}/{n} converged",
        "status     " + ", ".join(f"{k}: {v}" for k, v in sorted(status.items())),
        "",
        f"{'':26s}{'min':>12s}{'median':>12s}{'max':>12s}",
    ]
    for label, values, fmt in rows:
        cells = [fmt.format(v) if math.isfinite(v) else "inf" if v == math.inf else "n/a"
                 for v in _stats(values, keep_inf=label.startswith("excess"))]
        lines.append(f"{label:26s}" + "".join(f"{c:>12s}" for c in cells))
    stable = result.get("closed_loop_stable")
    if stable is not None:
        excess = result.get("excess_cost") or []
        finite = n - sum(v is None for v in excess)
        lines.append(f"closed loop stable        {sum(stable)}/{n} episode(s) (spectral radius < 1); discounted "
                     f"cost J(K) finite in {finite}/{n} (sqrt(gamma) radius < 1)")
    flagged = [(b, d) for b, d in enumerate(result.get("status_detail") or []) if d["status"] != "ok"]
    if flagged:
        lines.append("")
        for b, d in flagged[:MAX_FLAGGED]:
            lines.append(f"episode {b}: {d['status']}: {d['message']}")
        if len(flagged) > MAX_FLAGGED:
            lines.append(f"... and {len(flagged) - MAX_FLAGGED} more flagged episodes (result.json status_detail)")
    radius = (result.get("closed_loop_radius") or {}).get("optimal") or []
    unstable = [b for b, r in enumerate(radius) if r is not None and r >= 1.0]
    if unstable:
        lines += ["", f"note: K* itself does not stabilize the plant in episode(s) {unstable[:MAX_FLAGGED]}: "
                  "a discounted optimum only needs sqrt(gamma) radius < 1; raise cost.gamma"]
    lines += _tracking_note(result)
    warning = (result.get("validation_check") or {}).get("warning")
    if warning:
        lines += ["", f"warning: {warning}"]
    if result.get("K_star") is None:
        seen = "learned from a recorded log" if result.get("schedule") == "recorded" else \
            "seen only through reset/step"
        lines += ["", f"note: no model, no K*: the plant was {seen}, so H*, K*, the errors, the evaluation "
                  "and the closed-loop radius are n/a; give validation: {kind: state_space, A, B, C} to "
                  "compare with a model"]
    covers = WALL_TIME.get(result.get("schedule"), "learning and evaluation")
    lines += ["", f"wall time  {result['wall_time_s']:.2f} s of {covers} (not counted: starting Python and "
              "torch, building the problem and K*)"]
    return "\n".join(lines)
