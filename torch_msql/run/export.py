"""The learned controller of a finished run, out of the run folder.

    torch-msql export --run-dir DIR [--episode I] --out FILE.npz

:func:`controller_from_result` reads ``DIR/config.yaml`` and ``DIR/result.json`` (of ``train``,
``fit``, ...) and returns episode I's gain ``u = -K zp`` as a discrete python-control
``StateSpace`` (:func:`~torch_msql.system.control_io.controller_to_control`: inputs y and w,
output u, its state the window). The command writes the same controller's matrices without
python-control: NPZ arrays ``A, B, C, D`` (``s[k+1] = A s + B [y; w]``, ``u = C s + D [y; w]``),
``dt`` (the sampling period in seconds, NaN where the run has none), ``inputs``, ``outputs``,
``states`` (the signal names), ``K`` (episode I's gain, ``(m, nzp)``) and ``window`` (N).
A run of the servo formulation (``cost.formulation: servo``) exports the same contract, inputs
y and w, output u, with its internal model inside (state: past v, e and u; result.json's
``internal_model``), so a user closes the loop without knowing which formulation learned it.

The sizes come from the run: N from ``learner.window``, m and ``nzp = (m + p) N + q`` from K,
q from the log's sizes (``fit``) or the reference (a sinusoid: 2; an exosystem: its F). The
period: the plant's ``T`` (ups_inverter, continuous), else the validation model's, else the
sinusoid reference's ``T``; a ``state_space`` plant has none.
"""

from __future__ import annotations

import io
import json
import math
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import yaml

from ..errors import ConfigError
from ..system.control_io import controller_matrices, controller_to_control
from .exits import _Parser, run_main
from .plant_kinds import sampling_period
from .rundir import atomic_write_bytes

__all__ = ["RunController", "load_run_controller", "controller_from_result", "main"]


class RunController(NamedTuple):
    """Episode ``episode`` of a run's learned gain and what the exported controller needs."""

    K: torch.Tensor           # (m, nzp), nzp = (m + p) N + q
    window: int               # N
    noutputs: int             # p
    nexo: int                 # q
    dt: float | None          # sampling period, s (None: the run has none)
    episode: int
    status: str | None = None     # the episode's final status (None: result.json gives none)
    run_state: str | None = None  # completed, interrupted or failed
    internal_model: tuple | None = None   # servo: (a (d,), Cr (p, q)); lqt: None


def _read(run_dir: Path, name: str, parse):
    path = run_dir / name
    if not path.is_file():
        raise ConfigError(f"--run-dir {str(run_dir)!r}: no {name} there (give the folder of a finished "
                          "train or fit run)")
    try:
        return parse(path.read_text(encoding="utf-8"))
    except (ValueError, yaml.YAMLError, UnicodeDecodeError, OSError) as exc:
        raise ConfigError(f"--run-dir {str(run_dir)!r}: {name} cannot be read ({exc})".replace("\n", " ")) from None


def _period(config: dict, episode: int) -> float | None:
    for section in ("plant", "validation"):
        T = sampling_period(config.get(section) or {}, episode)
        if T is not None:
            return T
    ref = config.get("reference") or {}
    return float(ref["T"]) if ref.get("kind") == "sinusoid" and ref.get("T") is not None else None


def _nexo(config: dict, result: dict, where: str) -> int:
    sizes = (result.get("data") or {}).get("sizes")
    if sizes:
        return int(sizes["q"])
    ref = config.get("reference") or {}
    if ref.get("kind") == "sinusoid":
        return 2
    if ref.get("kind") == "exosystem":
        return int(np.asarray(ref["F"], dtype=float).shape[-1])
    raise ConfigError(f"{where}: config.yaml gives no reference (nor result.json the log's sizes), so the "
                      "controller's w size q is unknown")


def load_run_controller(run_dir: str | Path, episode: int = 0) -> RunController:
    """Episode ``episode`` of the run in ``run_dir``: its K, sizes and period (module doc); one
    :class:`ConfigError` line when the folder, its files, its K or the episode do not fit."""
    run_dir = Path(run_dir)
    where = f"--run-dir {str(run_dir)!r}"
    if not run_dir.is_dir():
        raise ConfigError(f"{where}: " + ("not a folder" if run_dir.exists() else "does not exist"))
    config = _read(run_dir, "config.yaml", yaml.safe_load)
    result = _read(run_dir, "result.json", json.loads)
    if not isinstance(config, dict) or not isinstance(result, dict):
        raise ConfigError(f"{where}: config.yaml and result.json must each hold a mapping")
    if result.get("K") is None and result.get("tables"):      # a chunked sweep: K in arrays.npz
        raise ConfigError(f"{where}: a run in chunks keeps K in arrays.npz, not in result.json; export "
                          "from the folder of the chunk that holds the episode (shards/rank_R/chunk_J)")
    if result.get("K") is None:
        raise ConfigError(f"{where}: result.json has no learned K (run_state {result.get('run_state')!r}); "
                          "export needs a run that learned a gain")
    K = torch.as_tensor(np.asarray(result["K"], dtype=np.float64))
    K = K if K.dim() == 3 else K.unsqueeze(0)
    batch, m, nzp = K.shape
    if not -batch <= episode < batch:
        raise ConfigError(f"--episode: {episode} is out of range; the run has {batch} episode(s), 0..{batch - 1}")
    episode %= batch
    if not bool(torch.isfinite(K[episode]).all()):
        raise ConfigError(f"{where}: episode {episode}'s K holds NaN or Inf (status "
                          f"{(result.get('status') or ['?'] * batch)[episode]!r}); nothing to export")
    N = int(config["learner"]["window"])
    status = (result.get("status") or [None] * batch)[episode]
    im = result.get("internal_model")
    if result.get("formulation") == "servo":      # K acts on [vbar; ebar]; w enters through e
        if not im:
            raise ConfigError(f"{where}: a servo run's result.json lacks internal_model; config.yaml and "
                              "result.json do not belong together")
        a, Cr = np.asarray(im["a"][episode], dtype=float), np.asarray(im["Cr"][episode], dtype=float)
        p, q = Cr.shape
        if nzp != (m + p) * N:
            raise ConfigError(f"{where}: K has {nzp} columns, but the servo window needs (m + p) N = "
                              f"{(m + p) * N}; config.yaml and result.json do not belong together")
        return RunController(K[episode], N, p, q, _period(config, episode), episode, status,
                             result.get("run_state"), (a, Cr))
    q = _nexo(config, result, where)
    p, rest = divmod(nzp - q, N)
    p -= m
    if rest or p < 1:
        raise ConfigError(f"{where}: K has {nzp} columns, which (m + p) N + q cannot give with m = {m}, "
                          f"N = {N}, q = {q}; config.yaml and result.json do not belong together")
    return RunController(K[episode], N, p, q, _period(config, episode), episode, status, result.get("run_state"))


def warning_line(c: RunController) -> str | None:
    """One line when the exported gain is not a finished run's ``ok`` (None when it is)."""
    if c.status == "ok" and c.run_state == "completed":
        return None
    return (f"warning: episode {c.episode}'s status is {c.status or 'unknown'} (run_state {c.run_state or 'unknown'}), "
            "not ok: the exported controller is the gain that run ended with, not a converged one")


def controller_from_result(run_dir: str | Path, episode: int = 0):
    """The learned controller of episode ``episode`` of the run in ``run_dir``.

    A discrete ``control.StateSpace`` (inputs ``y[i]``, ``w[i]``; output ``u[i]``; state the
    window; ``dt`` the run's sampling period, ``True`` where it has none). Needs python-control
    (the extra ``control``; else one :class:`MsqlInputError` line).

    Parameters
    ----------
    run_dir : str or Path
        The folder of a finished run (config.yaml, result.json).
    episode : int
        Which episode's gain (negative counts from the end).

    Returns
    -------
    control.StateSpace
        The controller ``u = -K zp``: p + q inputs, m outputs.

    Raises
    ------
    ConfigError
        The folder, its files, its K or the episode do not fit (one line).
    MsqlInputError
        python-control is not installed.
    """
    c = load_run_controller(run_dir, episode)
    return controller_to_control(c.K, c.window, c.noutputs, c.nexo, dt=c.dt, internal_model=c.internal_model)


def export_npz(run_dir: str | Path, out: str | Path, episode: int = 0) -> RunController:
    """Write the controller's arrays (module doc) to ``out``, a new ``.npz`` file in an existing
    folder; no python-control needed. Returns what was exported."""
    out = Path(out)
    if out.suffix != ".npz":
        raise ConfigError(f"--out {str(out)!r}: give a file name ending in .npz")
    if out.exists():
        raise ConfigError(f"--out {str(out)!r}: already exists; export never overwrites, choose a new name")
    if not out.parent.is_dir():
        raise ConfigError(f"--out {str(out)!r}: the folder {str(out.parent)!r} does not exist")
    c = load_run_controller(run_dir, episode)
    M = controller_matrices(c.K, c.window, c.noutputs, c.nexo, internal_model=c.internal_model)
    buffer = io.BytesIO()
    np.savez(buffer, A=M.A, B=M.B, C=M.C, D=M.D, dt=np.float64(math.nan if c.dt is None else c.dt),
             inputs=np.array(M.inputs), outputs=np.array(M.outputs), states=np.array(M.states),
             K=c.K.numpy(), window=np.int64(c.window))
    atomic_write_bytes(out, buffer.getvalue())
    return c


def _parser():
    p = _Parser(prog="torch-msql export", description=__doc__.split("\n\n")[0])
    p.add_argument("--run-dir", required=True, metavar="DIR", help="folder of a finished run "
                   "(config.yaml, result.json)")
    p.add_argument("--episode", type=int, default=0, metavar="I", help="which episode's gain (default 0)")
    p.add_argument("--out", required=True, metavar="FILE.npz", help="the new NPZ file to write")
    p.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    return p


def _export(args) -> int:
    c = export_npz(args.run_dir, args.out, args.episode)
    m = c.K.shape[0]
    states = c.window * (m + c.noutputs) + len(c.internal_model[0]) * m if c.internal_model is not None \
        else c.window * (m + c.noutputs + c.nexo)
    print(f"wrote {args.out}: episode {c.episode}'s {'servo ' if c.internal_model is not None else ''}controller, "
          f"{states} states, inputs y (p = {c.noutputs}) and w (q = {c.nexo}), output u (m = {c.K.shape[0]}), "
          f"dt = {'unspecified' if c.dt is None else f'{c.dt:g} s'}")
    warning = warning_line(c)
    if warning is not None:
        print(warning, file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``torch-msql export``; the exit status (:mod:`.exits`)."""
    return run_main(_export, _parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
