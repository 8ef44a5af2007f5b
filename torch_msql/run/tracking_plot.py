"""The picture a run leaves of what its controller does: y and r against time, learned K and K*.

``tracking.png`` and ``tracking.pdf`` in the run folder (episode 0), and the same image in the
run's TensorBoard events (``eval/tracking``). Noise-free, on the model: the lqt problem's own
loop, or under the servo formulation the true plant with the exported controller
(:func:`~torch_msql.system.tracking.tracking_trajectory`). Nothing without a model.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..system.tracking import plot_steps, tracking_trajectory
from .plant_kinds import PLANT_KINDS

__all__ = ["write_tracking_figure", "FIGURE"]

FIGURE = "tracking"
# A screen's resolution: the run folder's picture is looked at, not printed (the PDF is vector);
# at the report's 300 dpi it cost seconds a run.
DPI = 120


def _period(problem) -> float | None:
    T = getattr(problem.servo.plant if problem.servo is not None else problem.plant, "sampling_period", None)
    return T if isinstance(T, float) else (T[0] if T else None)


def write_tracking_figure(run_dir: Path, config: dict, model, K: torch.Tensor, K_star: torch.Tensor | None,
                          tensorboard: bool, model_kind: str | None = None) -> Path | None:
    """Draw episode 0's loop under ``K`` (and ``K_star``) on the problem ``model`` (None: no model,
    nothing drawn); ``model_kind``: the config kind of the model (its output unit, :mod:`.plant_kinds`); returns
    the PNG's path."""
    if model is None or not torch.isfinite(K[0]).all():
        return None
    from .. import figures              # matplotlib: only when a figure is drawn
    steps = plot_steps(model, K_star if K_star is not None else K)
    curves = {"learned K": K}
    if K_star is not None:
        curves["K*"] = K_star
    ys, r = {}, None
    for label, gain in curves.items():
        y, r = tracking_trajectory(model, gain, steps, first=1)
        ys[label] = y[0]
    T = _period(model)
    t = torch.arange(steps, dtype=torch.float64) * (T if T else 1.0)
    title = f"{config['name']}: tracking of r by y ({config['cost'].get('formulation', 'lqt')}, episode 0)"
    unit = PLANT_KINDS[model_kind].unit if model_kind in PLANT_KINDS else ""
    fig = figures.run_tracking_figure(t, r[0], ys, unit=unit, time_unit="s" if T else "samples", title=title)
    path = figures.save(fig, Path(run_dir) / FIGURE, dpi=DPI)
    if tensorboard:
        figures.to_tensorboard(run_dir, {f"eval/{FIGURE}": path})
    return path
