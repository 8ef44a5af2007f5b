"""The exported controller closed around the true plant, in code that shares nothing with the learner.

    OMP_NUM_THREADS=1 python benchmarks/exported_loop.py RUN_DIR CONTROLLER.npz [--steps 4000] [--png OUT]

RUN_DIR: a finished ``torch-msql train`` run; CONTROLLER.npz: ``torch-msql export --run-dir RUN_DIR
--out CONTROLLER.npz``. The true plant is rebuilt here from the run's config.yaml (``plant.kind``
continuous: its Ac, Bc, C; ups_inverter: the inverter's physics from Lf, Cf, r, Ro) and sampled by
scipy's zero-order hold at the controller's dt; the reference from ``reference`` (an exosystem's
F, w0, Cr, or a sinusoid). The loop runs in NumPy from rest: y = C x, u = Cc s + Dc [y; w], then
x, s, w step. Prints RMS(e)/RMS(r) over the second half and the last y and r (result.json's
``tracking.ratio`` is the same measure over the steady state); ``--png`` draws y against r.
"""

from __future__ import annotations

import argparse

import numpy as np
import scipy.signal
import yaml


def true_plant(cfg: dict, T: float):
    pl = cfg["plant"]
    if pl["kind"] == "continuous":
        Ac, Bc, C = (np.array(pl[k], float) for k in ("Ac", "Bc", "C"))
    elif pl["kind"] == "ups_inverter":      # states (i_L, v_C), input the bridge voltage, output v_C
        Lf, Cf, r, Ro = (float(pl[k]) for k in ("Lf", "Cf", "r", "Ro"))
        Ac = np.array([[-r / Lf, -1 / Lf], [1 / Cf, -1 / (Ro * Cf)]])
        Bc, C = np.array([[1 / Lf], [0.0]]), np.array([[0.0, 1.0]])
    else:
        raise SystemExit(f"plant.kind {pl['kind']!r}: only continuous and ups_inverter are rebuilt here")
    A, B, *_ = scipy.signal.cont2discrete((Ac, Bc, C, np.zeros((C.shape[0], Bc.shape[1]))), T, "zoh")
    return A, B, C


def reference(cfg: dict, T: float):
    ref = cfg["reference"]
    if ref["kind"] == "exosystem":
        return np.array(ref["F"], float), np.array(ref["w0"], float), np.array(ref["Cr"], float)
    om = 2 * np.pi * float(ref["freq_hz"]) * T       # sinusoid: w = a [sin, cos], r = w1
    F = np.array([[np.cos(om), np.sin(om)], [-np.sin(om), np.cos(om)]])
    phase = float(ref.get("phase", 0.0))
    return F, float(ref["amplitude"]) * np.array([np.sin(phase), np.cos(phase)]), np.array([[1.0, 0.0]])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("controller")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--png")
    args = ap.parse_args()
    cfg = yaml.safe_load(open(f"{args.run_dir}/config.yaml"))
    ctl = np.load(args.controller, allow_pickle=True)
    T = float(ctl["dt"])
    A, B, C = true_plant(cfg, T)
    F, w, Cr = reference(cfg, T)
    Ak, Bk, Ck, Dk = (ctl[k] for k in ("A", "B", "C", "D"))
    x, s = np.zeros(A.shape[0]), np.zeros(Ak.shape[0])
    ys, rs = [], []
    for _ in range(args.steps):
        y = C @ x
        v = np.concatenate([y, w])
        u = Ck @ s + Dk @ v
        ys.append(y), rs.append(Cr @ w)
        x, s, w = A @ x + B @ u, Ak @ s + Bk @ v, F @ w
    ys, rs = np.array(ys), np.array(rs)
    e, r = ys[args.steps // 2:] - rs[args.steps // 2:], rs[args.steps // 2:]
    print(f"RMS(e)/RMS(r) over the second half {np.sqrt((e ** 2).mean() / (r ** 2).mean()):.3e}; "
          f"last y {ys[-1].round(6).tolist()} r {rs[-1].round(6).tolist()}; max|y| {np.abs(ys).max():.4g}")
    if args.png:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        plt.plot(ys[:, 0], label="y"), plt.plot(rs[:, 0], "--", label="r"), plt.legend()
        plt.xlabel("sample"), plt.savefig(args.png, dpi=80)


if __name__ == "__main__":
    main()
