"""The paper's figures (SPEC section 5) and this project's own, as matplotlib figures.

Each function takes plain arrays (numpy or torch, one episode unless stated) and returns a
``Figure``; :func:`save` writes a PNG (small, legible at a glance), :func:`to_tensorboard` adds
figures to a run's TensorBoard events as images. Non-interactive (Agg backend) throughout.
Time axes are in seconds; signals in volts by default (``unit``).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.patches  # noqa: E402
import matplotlib.ticker  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["tracking_figure", "error_figure", "dH_figure", "gain_figure", "input_figure",
           "probing_figure", "ro_sweep_figure", "step_size_figure", "error_per_iteration_figure",
           "load_step_figure", "save", "to_tensorboard"]

SIZE = (7.0, 3.4)
DPI = 100
COLORS = plt.rcParams["axes.prop_cycle"].by_key()["color"]
STYLES = ("-", "--", "-.", ":")          # curves that coincide stay distinguishable
MARKERS = ("o", "s", "^", "D", "v")


def _np(a) -> np.ndarray:
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    return np.asarray(a, dtype=float)


def _figure(title: str, size=SIZE):
    fig, ax = plt.subplots(figsize=size, dpi=DPI, layout="constrained")
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)
    return fig, ax


def _mark_learning(ax, learn_end: float | None, label: str = "learning ends"):
    if learn_end is not None:
        ax.axvspan(0, learn_end, color="0.9", zorder=0)
        ax.axvline(learn_end, color="0.4", lw=0.8, ls=":")
        ax.text(learn_end, 0.97, f" {label} ({learn_end:.4f} s)", transform=ax.get_xaxis_transform(),
                va="top", ha="left", fontsize=8, color="0.3")


def tracking_figure(t, y, r, learn_end=None, unit="V", title="Fig. 2: tracking of r by y"):
    """``y``, ``r`` ``(T,)`` against ``t (T,)`` seconds."""
    fig, ax = _figure(title)
    ax.plot(_np(t), _np(r), color="k", lw=1.0, ls="--", label="reference r")
    ax.plot(_np(t), _np(y), color=COLORS[0], lw=1.2, label="output y")
    _mark_learning(ax, learn_end)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"voltage ({unit})")
    ax.legend(loc="lower left", fontsize=8)
    return fig


def _time_figure(t, v, color, ylabel, learn_end, title):
    """One signal against time (s), with the end of learning marked."""
    fig, ax = _figure(title)
    ax.plot(_np(t), _np(v), color=color, lw=1.0)
    _mark_learning(ax, learn_end)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    return fig


def error_figure(t, e, learn_end=None, unit="V", title="Fig. 3: tracking error e = y - r"):
    return _time_figure(t, e, COLORS[3], f"tracking error ({unit})", learn_end, title)


def dH_figure(curves: dict, marks: dict | None = None,
              title="Figs. 4-5: ||H^(j+1) - H^j|| per iteration, multistep against one-step"):
    """``curves``: label -> per-iteration values (index 0 is iteration 1); ``marks``: label ->
    (iteration, value) points drawn as stars (the paper's printed numbers)."""
    fig, ax = _figure(title)
    for i, (label, values) in enumerate(curves.items()):
        v = _np(values)
        ax.semilogy(np.arange(1, len(v) + 1), v, marker=MARKERS[i % 5], ms=3.5, lw=1.3, ls=STYLES[i % 4],
                    color=COLORS[i % 10], label=label)
    for i, (label, (j, value)) in enumerate((marks or {}).items()):
        ax.semilogy([j], [value], marker="*", ms=12, ls="none", color=COLORS[(i + 6) % 10], label=label)
    ax.set_xlabel("iteration j")
    ax.set_ylabel("max |H^(j+1) - H^j|")
    ax.legend(fontsize=8)
    return fig


def gain_figure(K_history, K_star, labels=None, title="Fig. 6: components of K per iteration (dashed: K*)"):
    """``K_history (iterations, c)`` (row 0: K^0), ``K_star (c,)``."""
    Kh, Ks = _np(K_history), _np(K_star).reshape(-1)
    fig, ax = _figure(title)
    j = np.arange(Kh.shape[0])
    for c in range(Kh.shape[1]):
        name = labels[c] if labels else f"K{c + 1}"
        ax.plot(j, Kh[:, c], marker="o", ms=3, lw=1.2, color=COLORS[c % 10], label=name)
        ax.axhline(Ks[c], color=COLORS[c % 10], lw=0.9, ls="--")
    ax.set_xlabel("iteration j")
    ax.set_ylabel("gain component (V per V)")
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    fig.legend(fontsize=7.5, ncol=min(6, Kh.shape[1]), loc="outside lower center", title="gain on",
               title_fontsize=7.5)
    return fig


def input_figure(t, u, learn_end=None, unit="V", title="Fig. 7: control input u (bridge voltage)"):
    return _time_figure(t, u, COLORS[2], f"input u ({unit})", learn_end, title)


def probing_figure(t, probe, learn_end=None, paper_end=None, unit="V",
                   title="Fig. 8: probing (excitation) signal"):
    fig, ax = _figure(title)
    ax.plot(_np(t), _np(probe), color=COLORS[4], lw=0.8)
    _mark_learning(ax, learn_end, "probing ends here")
    if paper_end is not None:
        ax.axvline(paper_end, color=COLORS[3], lw=0.9, ls="--")
        ax.text(paper_end, 0.03, f" paper: ends at {paper_end} s", transform=ax.get_xaxis_transform(),
                fontsize=8, color=COLORS[3])
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"probing ({unit})")
    return fig


def ro_sweep_figure(t, e, Ro, unit="V", title="Fig. 9: tracking error for load resistance Ro in [40, 60] ohm"):
    """``e (episodes, T)``, ``Ro (episodes,)``; colour by Ro. The curves lie on top of each other
    at this scale, so the lower panel shows each one's difference from the middle Ro's."""
    E, R = _np(e), _np(Ro).reshape(-1)
    fig, axes = plt.subplots(2, 1, figsize=(7.0, 5.0), dpi=DPI, sharex=True, layout="constrained",
                             height_ratios=(3, 2))
    axes[0].set_title(title, fontsize=10)
    cmap = plt.get_cmap("viridis")
    norm = matplotlib.colors.Normalize(vmin=R.min(), vmax=max(R.max(), R.min() + 1e-9))
    mid = int(np.argmin(np.abs(R - np.median(R))))
    for b in range(E.shape[0]):
        axes[0].plot(_np(t), E[b], color=cmap(norm(R[b])), lw=0.8)
        axes[1].plot(_np(t), E[b] - E[mid], color=cmap(norm(R[b])), lw=0.8)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    bar = fig.colorbar(matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap), ax=axes, pad=0.01)
    bar.set_label("Ro (ohm)")
    axes[0].set_ylabel(f"tracking error ({unit})")
    axes[1].set_ylabel(f"minus Ro = {R[mid]:g} ohm ({unit})")
    axes[1].set_xlabel("time (s)")
    return fig


def step_size_figure(N_j, title="Fig. 10: step size N_j = 1 + floor(beta sqrt(j)) per iteration"):
    v = _np(N_j)
    fig, ax = _figure(title)
    ax.step(np.arange(len(v)), v, where="post", color=COLORS[1], lw=1.5)
    ax.plot(np.arange(len(v)), v, "o", ms=4, color=COLORS[1])
    ax.set_xlabel("iteration j")
    ax.set_ylabel("N_j (samples)")
    return fig


def error_per_iteration_figure(curves: dict, ylabel="max |H - H*|",
                               title="Error against the Riccati optimum per iteration"):
    """``curves``: label -> per-iteration errors (iteration 1 first), on one log axis."""
    fig, ax = _figure(title)
    for i, (label, values) in enumerate(curves.items()):
        v = _np(values)
        ax.semilogy(np.arange(1, len(v) + 1), v, marker=MARKERS[i % 5], ms=2.5, lw=1.2, ls=STYLES[i % 4],
                    color=COLORS[i % 10], label=label)
    ax.set_xlabel("iteration j")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)
    return fig


def load_step_figure(result: dict, unit="V"):
    """The online run of :func:`torch_msql.online.run_online` (episode 0): tracking error,
    probing, detector statistic and gain errors through the load step."""
    s = result["_series"]
    T = result["sampling_period_s"] or 1.0
    tu = "s" if result["sampling_period_s"] else "samples"
    e, probe = _np(s["e"][0, :, 0]), _np(s["probe"][0, :, 0])
    t = np.arange(len(e)) * T
    fig, axes = plt.subplots(4, 1, figsize=(7.0, 7.6), dpi=DPI, sharex=True, layout="constrained")
    change = ", ".join(f"{k} -> {v}" for k, v in result["plant_after"].items())
    axes[0].set_title(f"Load step ({change}) at {result['step_at'] * T:.4g} {tu}: detect, re-learn, "
                      "settle", fontsize=10)
    axes[0].plot(t, e, color=COLORS[3], lw=0.8)
    axes[0].set_ylabel(f"error e ({unit})")
    axes[1].plot(t, probe, color=COLORS[4], lw=0.7)
    axes[1].set_ylabel(f"probing ({unit})")
    stat = _np(s["stat"][0])
    axes[2].set_yscale("log")
    axes[2].plot(t, np.where(stat > 0, stat, np.nan), color=COLORS[0], lw=0.9, label="detector")
    axes[2].axhline(result["threshold"], color="k", ls="--", lw=0.9, label=f"threshold {result['threshold']:g}")
    axes[2].set_ylabel("Bellman residual\n(relative)")
    axes[2].legend(fontsize=7, loc="upper left")
    axes[3].semilogy(t, _np(s["K_err_before"][0]), color=COLORS[1], lw=1.1, label="max|K - K*(before)|")
    axes[3].semilogy(t, _np(s["K_err_after"][0]), color=COLORS[2], lw=1.1, label="max|K - K*(after)|")
    axes[3].set_ylabel("gain error")
    axes[3].legend(fontsize=7, loc="upper left")
    axes[3].set_xlabel(f"time ({tu})")
    for ev in result["events"]:
        if ev["event"] == "detected":
            axes[2].plot([ev["sample"] * T], [ev["statistic"][0]], "v", color=COLORS[3], ms=7)
    from matplotlib.lines import Line2D
    handles = [Line2D([], [], color="k", lw=1.0, label="load step"),
               Line2D([], [], color=COLORS[3], lw=0.8, ls=":", label="detected"),
               Line2D([], [], color=COLORS[2], lw=0.8, ls="--", label="re-learned"),
               matplotlib.patches.Patch(color="0.9", label="learning (probing)")]
    axes[0].legend(handles=handles, fontsize=7, loc="lower left", ncol=4, framealpha=0.9)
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
    return fig


def save(fig, path: str | Path, close: bool = True) -> Path:
    """Write ``fig`` as a PNG with a 256-colour palette (line plots lose nothing visible and the
    file is about a third of the size: docs/ keeps a copy of every figure)."""
    import io

    from PIL import Image
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=DPI, format="png")
    image = Image.open(buffer).convert("RGB")
    image.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(path, optimize=True)
    if close:
        plt.close(fig)
    return path


def to_tensorboard(log_dir: str | Path, figures: dict, step: int = 0) -> None:
    """Add ``figures`` (tag -> Figure, or the path of a PNG already saved, which is not drawn
    again) to TensorBoard events in ``log_dir`` as images."""
    from torch.utils.tensorboard import SummaryWriter
    writer = SummaryWriter(log_dir=str(log_dir))
    try:
        for tag, fig in figures.items():
            if isinstance(fig, (str, Path)):
                image = plt.imread(str(fig))[..., :3]                  # (H, W, 3) floats in [0, 1]
                writer.add_image(tag, image, global_step=step, dataformats="HWC")
            else:
                writer.add_figure(tag, fig, global_step=step, close=False)
    finally:
        writer.close()
