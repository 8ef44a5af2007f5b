"""The paper's figures (SPEC section 5) and this project's own, as matplotlib figures.

Each function takes plain arrays (numpy or torch, one episode unless stated) and returns a
``Figure``; :func:`save` writes it as a PDF (vector, for print) and a 300-dpi PNG (for the
Markdown), :func:`to_tensorboard` adds figures to a run's TensorBoard events as images.
Non-interactive (Agg backend) throughout. Sizes in inches at journal widths (7 in: two columns),
text no smaller than 8 pt. Time axes in seconds (``time_unit="samples"`` when the plant has no
sampling period); signals in ``unit`` (volts for the inverter; "" when the config gives none).
Every norm is named as it is computed: max|.| is the largest absolute entry.
"""

from __future__ import annotations

import functools
import io
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.image  # noqa: E402
import matplotlib.patches  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

__all__ = ["tracking_figure", "run_tracking_figure", "error_figure", "dH_figure", "gain_figure", "input_figure",
           "probing_figure", "ro_sweep_figure", "step_size_figure", "error_per_iteration_figure",
           "load_step_figure", "save", "to_tensorboard", "subplots"]

SIZE = (7.0, 3.4)
TALL = (7.0, 4.6)         # room for a legend below the axes
DPI = 300                 # the PNG's resolution (the PDF is vector)
STYLE = {"font.size": 9, "axes.titlesize": 10, "axes.labelsize": 9, "legend.fontsize": 8.5,
         "legend.title_fontsize": 8.5, "xtick.labelsize": 8.5, "ytick.labelsize": 8.5}
SAVE_STYLE = {"pdf.fonttype": 42}      # TrueType in the PDF: text stays text (journals ask for it)
# the units of the plant keys a load step may change (config schema, ups_inverter)
PLANT_UNITS = {"Lf": "H", "Cf": "F", "r": "ohm", "Ro": "ohm", "T": "s"}
COLORS = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
STYLES = ("-", "--", "-.", ":")          # curves that coincide stay distinguishable
MARKERS = ("o", "s", "^", "D", "v")


def subplots(*args, figsize=None, dpi=None, layout=None, **kwargs):
    """``pyplot.subplots`` without pyplot, whose import cost 0.2 s of every run (nothing here is
    shown on a screen): a ``Figure`` (Agg for PNG, the PDF backend for PDF when saved) and its
    axes, as ``Figure.subplots`` gives them."""
    fig = Figure(figsize=figsize, dpi=dpi, layout=layout)
    return fig, fig.subplots(*args, **kwargs)


def _styled(draw):
    """Draw under :data:`STYLE` without changing the caller's matplotlib settings."""
    @functools.wraps(draw)
    def wrapper(*args, **kwargs):
        with matplotlib.rc_context(STYLE):
            return draw(*args, **kwargs)
    return wrapper


def _np(a) -> np.ndarray:
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    return np.asarray(a, dtype=float)


def _figure(title: str, size=SIZE):
    fig, ax = subplots(figsize=size, dpi=DPI, layout="constrained")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    return fig, ax


def _label(name: str, unit: str) -> str:
    """An axis label with its unit in brackets, or without when there is none."""
    return f"{name} ({unit})" if unit else name


def _mark_learning(ax, learn_end: float | None, time_unit: str = "s", label: str = "learning ends"):
    """Shade the learning phase and label its end inside the axes: on the side of the line with
    the room (right of it in the first half of the time axis, left of it in the second)."""
    if learn_end is None:
        return
    ax.axvspan(0, learn_end, color="0.9", zorder=0)
    ax.axvline(learn_end, color="0.4", lw=0.8, ls=":")
    lo, hi = ax.get_xlim()
    right = (learn_end - lo) < 0.5 * (hi - lo)
    value = f"{learn_end:.4g} {time_unit}"
    ax.text(learn_end, 0.97, f" {label} ({value}) ",
            transform=ax.get_xaxis_transform(), va="top", ha="left" if right else "right", fontsize=8,
            color="0.25", bbox=dict(boxstyle="square,pad=0.15", fc="white", ec="none", alpha=0.85))


@_styled
def tracking_figure(t, y, r, learn_end=None, unit="V", time_unit="s", title="Fig. 2: tracking of r by y"):
    """``y``, ``r`` ``(T,)`` against ``t (T,)``."""
    fig, ax = _figure(title)
    ax.plot(_np(t), _np(r), color="k", lw=1.0, ls="--", label="reference r")
    ax.plot(_np(t), _np(y), color=COLORS[0], lw=1.2, label="output y")
    _mark_learning(ax, learn_end, time_unit)
    ax.set_xlabel(_label("time", time_unit))
    ax.set_ylabel(_label("output and reference", unit))
    ax.legend(loc="lower left", framealpha=0.9)
    return fig


@_styled
def run_tracking_figure(t, r, curves: dict, unit="", time_unit="s", title="tracking of r by y"):
    """What a run's controller does: ``r (T, p)`` and for each label of ``curves`` (e.g. learned K,
    K*) its ``y (T, p)`` above, its ``e = y - r`` below, against ``t (T,)``."""
    t, r = _np(t), _np(r).reshape(len(t), -1)
    fig, (top, bottom) = subplots(2, 1, figsize=TALL, dpi=DPI, layout="constrained", sharex=True)
    top.set_title(title)
    for ax in (top, bottom):
        ax.grid(True, alpha=0.3)
    for j in range(r.shape[1]):
        top.plot(t, r[:, j], color="k", lw=1.0, ls="--", label="reference r" if j == 0 else None)
    for i, (label, y) in enumerate(curves.items()):
        y = _np(y).reshape(len(t), -1)
        for j in range(y.shape[1]):
            kw = dict(color=COLORS[i % len(COLORS)], ls=STYLES[i % len(STYLES)], lw=1.2)
            top.plot(t, y[:, j], label=f"y, {label}" if j == 0 else None, **kw)
            bottom.plot(t, y[:, j] - r[:, j], label=f"e, {label}" if j == 0 else None, **kw)
    top.set_ylabel(_label("output and reference", unit))
    bottom.set_ylabel(_label("tracking error e = y - r", unit))
    bottom.set_xlabel(_label("time", time_unit))
    top.legend(loc="upper right", framealpha=0.9)
    bottom.legend(loc="upper right", framealpha=0.9)
    return fig


def _time_figure(t, v, color, ylabel, learn_end, time_unit, title, label="learning ends"):
    """One signal against time, with the end of learning marked."""
    fig, ax = _figure(title)
    ax.plot(_np(t), _np(v), color=color, lw=1.0)
    _mark_learning(ax, learn_end, time_unit, label)
    ax.set_xlabel(_label("time", time_unit))
    ax.set_ylabel(ylabel)
    return fig


@_styled
def error_figure(t, e, learn_end=None, unit="V", time_unit="s", title="Fig. 3: tracking error e = y - r"):
    return _time_figure(t, e, COLORS[3], _label("tracking error e", unit), learn_end, time_unit, title)


@_styled
def dH_figure(curves: dict, marks: dict | None = None,
              title="Figs. 4-5: max|H^(j+1) - H^j| per iteration, multistep against one-step"):
    """``curves``: label -> per-iteration values (index 0 is iteration 1); ``marks``: label ->
    (iteration, value) points drawn as stars (the paper's printed numbers)."""
    fig, ax = _figure(title, TALL)
    for i, (label, values) in enumerate(curves.items()):
        v = _np(values)
        ax.semilogy(np.arange(1, len(v) + 1), v, marker=MARKERS[i % 5], ms=3.5, lw=1.3, ls=STYLES[i % 4],
                    color=COLORS[i % 10], label=label)
    for i, (label, (j, value)) in enumerate((marks or {}).items()):
        ax.semilogy([j], [value], marker="*", ms=12, ls="none", color=COLORS[(i + 6) % 10], label=label)
    ax.set_xlabel("iteration j")
    ax.set_ylabel("max|H^(j+1) - H^j|")
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    fig.legend(loc="outside lower center", ncol=2)
    return fig


@_styled
def gain_figure(K_history, K_star, labels=None, title="Fig. 6: components of K per iteration (dashed: K*)"):
    """``K_history (iterations, c)`` (row 0: K^0), ``K_star (c,)``."""
    Kh, Ks = _np(K_history), _np(K_star).reshape(-1)
    names = labels or [f"K{c + 1}" for c in range(Kh.shape[1])]
    ncol = 6 if max(map(len, names)) <= 8 else 4           # legend rows that fit the 7 in width
    rows = -(-len(names) // ncol)
    fig, ax = _figure(title, (SIZE[0], SIZE[1] + 0.25 * (rows - 1)))
    j = np.arange(Kh.shape[0])
    for c, name in enumerate(names):
        ax.plot(j, Kh[:, c], marker="o", ms=3, lw=1.2, color=COLORS[c % 10], ls=STYLES[(c // 10) % 4], label=name)
        ax.axhline(Ks[c], color=COLORS[c % 10], lw=0.9, ls="--")
    ax.set_xlabel("iteration j")
    ax.set_ylabel("gain component (input per signal)")
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    fig.legend(ncol=min(ncol, len(names)), loc="outside lower center", title="gain on")
    return fig


@_styled
def input_figure(t, u, learn_end=None, unit="V", time_unit="s", title="Fig. 7: control input u"):
    return _time_figure(t, u, COLORS[2], _label("input u", unit), learn_end, time_unit, title)


@_styled
def probing_figure(t, probe, learn_end=None, paper_end=None, unit="V", time_unit="s",
                   title="Fig. 8: probing (excitation) signal"):
    fig = _time_figure(t, probe, COLORS[4], _label("probing", unit), learn_end, time_unit, title,
                       "probing ends")
    ax = fig.axes[0]
    if paper_end is not None:
        ax.axvline(paper_end, color=COLORS[3], lw=0.9, ls="--")
        ax.text(paper_end, 0.04, f" paper: ends at {paper_end:g} {time_unit}", transform=ax.get_xaxis_transform(),
                fontsize=8, color=COLORS[3], bbox=dict(boxstyle="square,pad=0.15", fc="white", ec="none", alpha=0.85))
    return fig


@_styled
def ro_sweep_figure(t, e, Ro, unit="V", title=None):
    """``e (episodes, T)``, ``Ro (episodes,)`` ohm; colour by Ro. The curves lie on top of each
    other at this scale, so the lower panel shows each one's difference from the middle Ro's."""
    E, R = _np(e), _np(Ro).reshape(-1)
    title = title or f"Fig. 9: tracking error for load resistance Ro from {R.min():g} to {R.max():g} ohm"
    fig, axes = subplots(2, 1, figsize=(7.0, 5.0), dpi=DPI, sharex=True, layout="constrained",
                             height_ratios=(3, 2))
    axes[0].set_title(title)
    cmap = matplotlib.colormaps["viridis"]
    norm = matplotlib.colors.Normalize(vmin=R.min(), vmax=max(R.max(), R.min() + 1e-9))
    mid = int(np.argmin(np.abs(R - np.median(R))))
    for b in range(E.shape[0]):
        axes[0].plot(_np(t), E[b], color=cmap(norm(R[b])), lw=0.8)
        axes[1].plot(_np(t), E[b] - E[mid], color=cmap(norm(R[b])), lw=0.8)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    bar = fig.colorbar(matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap), ax=axes, pad=0.01)
    bar.set_label("Ro (ohm)")
    axes[0].set_ylabel(_label("tracking error e", unit))
    axes[1].set_ylabel(_label(f"difference from\nRo = {R[mid]:g} ohm", unit))
    axes[1].set_xlabel("time (s)")
    return fig


@_styled
def step_size_figure(N_j, used=None, beta=None, title=None):
    """``N_j`` by the rule for j = 0, 1, ...; ``used``: the N_j of the iterations a run made."""
    v = _np(N_j)
    title = title or ("Fig. 10: step size N_j = 1 + floor(beta sqrt(j)) per iteration" if beta is None else
                      f"Fig. 10: step size N_j = 1 + floor({beta:g} sqrt(j)) per iteration")
    fig, ax = _figure(title)
    ax.step(np.arange(len(v)), v, where="post", color=COLORS[1], lw=1.5, label="the rule")
    if used is not None:
        u = _np(used)
        ax.plot(np.arange(len(u)), u, "o", ms=4, color=COLORS[0], label=f"the run ({len(u)} iterations)")
        ax.legend(loc="lower right")
    ax.set_xlabel("iteration j")
    ax.set_ylabel("N_j (samples)")
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    return fig


@_styled
def error_per_iteration_figure(curves: dict, ylabel="max|H - H*|",
                               title="Error against the Riccati optimum per iteration"):
    """``curves``: label -> per-iteration errors (iteration 1 first), on one log axis."""
    fig, ax = _figure(title, TALL)
    for i, (label, values) in enumerate(curves.items()):
        v = _np(values)
        ax.semilogy(np.arange(1, len(v) + 1), v, marker=MARKERS[i % 5], ms=2.5, lw=1.2, ls=STYLES[i % 4],
                    color=COLORS[i % 10], label=label)
    ax.set_xlabel("iteration j")
    ax.set_ylabel(ylabel)
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    fig.legend(loc="outside lower center", ncol=2)
    return fig


@_styled
def load_step_figure(result: dict, unit="V"):
    """The online run of :func:`torch_msql.run.online.run_online` (episode 0): tracking error,
    probing, detector statistic and gain errors through the load step."""
    s = result["_series"]
    T = result["sampling_period_s"] or 1.0
    tu = "s" if result["sampling_period_s"] else "samples"
    e, probe = _np(s["e"][0, :, 0]), _np(s["probe"][0, :, 0])
    t = np.arange(len(e)) * T
    fig, axes = subplots(4, 1, figsize=(7.0, 7.6), dpi=DPI, sharex=True, layout="constrained")
    change = ", ".join(f"{k} -> {v:g} {PLANT_UNITS.get(k, '')}".rstrip() if isinstance(v, (int, float))
                       else f"{k} -> {v}" for k, v in result["plant_after"].items())
    axes[0].set_title(f"Load step ({change}) at {result['step_at'] * T:.4g} {tu}: detect, re-learn, settle")
    axes[0].plot(t, e, color=COLORS[3], lw=0.8)
    axes[0].set_ylabel(_label("error e", unit))
    axes[1].plot(t, probe, color=COLORS[4], lw=0.7)
    axes[1].set_ylabel(_label("probing", unit))
    stat = _np(s["stat"][0])
    axes[2].set_yscale("log")
    axes[2].plot(t, np.where(stat > 0, stat, np.nan), color=COLORS[0], lw=0.9, label="detector")
    axes[2].axhline(result["threshold"], color="k", ls="--", lw=0.9, label=f"threshold {result['threshold']:g}")
    axes[2].set_ylabel("Bellman residual\n(relative)")
    bottom, top = axes[2].get_ylim()
    axes[2].set_ylim(bottom, top * 30)          # room above the detection marks
    axes[3].semilogy(t, _np(s["K_err_before"][0]), color=COLORS[1], lw=1.1, label="max|K - K*(before)|")
    axes[3].semilogy(t, _np(s["K_err_after"][0]), color=COLORS[2], lw=1.1, label="max|K - K*(after)|")
    axes[3].set_ylabel("gain error\nmax|K - K*|")
    axes[3].set_xlabel(_label("time", tu))
    for ev in result["events"]:
        if ev["event"] == "detected":
            axes[2].plot([ev["sample"] * T], [ev["statistic"][0]], "v", color=COLORS[3], ms=7)
    for ax in axes:
        ax.grid(True, alpha=0.3)
        for mode, a, b in result["phases"]:
            if mode == "learn":
                ax.axvspan(a * T, b * T, color="0.9", zorder=0)
        ax.axvline(result["step_at"] * T, color="k", lw=1.0)
        if result["detected_at"] is not None:
            ax.axvline(result["detected_at"] * T, color=COLORS[3], lw=0.8, ls=":")
        if result["recovered_at"] is not None:
            ax.axvline(result["recovered_at"] * T, color=COLORS[2], lw=0.8, ls="--")
    # one legend for the markers of every panel, outside the axes (nothing covers a curve)
    handles = [Line2D([], [], color="k", lw=1.0, label="load step"),
               Line2D([], [], color=COLORS[3], lw=0.8, ls=":", label="detected"),
               Line2D([], [], color=COLORS[2], lw=0.8, ls="--", label="re-learned"),
               matplotlib.patches.Patch(color="0.9", label="learning (probing)")]
    for ax in axes[2:]:
        handles += ax.get_legend_handles_labels()[0]
    fig.legend(handles=handles, loc="outside lower center", ncol=4)
    return fig


def save(fig, path: str | Path, close: bool = True, dpi: int = DPI) -> Path:
    """Write ``fig`` as ``path`` (a PNG at 300 dpi, 256-colour palette: line plots lose nothing
    visible and the file is about a third of the size) and beside it as a PDF of the same name
    (vector, for print); returns the PNG's path."""
    path = Path(path).with_suffix(".png")
    path.parent.mkdir(parents=True, exist_ok=True)
    with matplotlib.rc_context(SAVE_STYLE):
        fig.savefig(path.with_suffix(".pdf"), format="pdf")
    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=dpi, format="png")
    image = Image.open(buffer).convert("RGB")
    image.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(
        path, optimize=True, dpi=(dpi, dpi))
    if close and "matplotlib.pyplot" in sys.modules:     # a figure a caller made with pyplot
        sys.modules["matplotlib.pyplot"].close(fig)
    return path


def to_tensorboard(log_dir: str | Path, figures: dict, step: int = 0) -> None:
    """Add ``figures`` (tag -> Figure, or the path of a PNG already saved, which is not drawn
    again) to TensorBoard events in ``log_dir`` as images."""
    from torch.utils.tensorboard import SummaryWriter    # only where TensorBoard is on (0.1 s)
    writer = SummaryWriter(log_dir=str(log_dir))
    try:
        for tag, fig in figures.items():
            if isinstance(fig, (str, Path)):
                image = matplotlib.image.imread(str(fig))[..., :3]      # (H, W, 3) floats in [0, 1]
                writer.add_image(tag, image, global_step=step, dataformats="HWC")
            else:
                writer.add_figure(tag, fig, global_step=step, close=False)
    finally:
        writer.close()
