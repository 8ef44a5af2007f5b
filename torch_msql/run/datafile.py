"""Recorded closed- or open-loop data for ``torch-msql fit``: CSV, NPZ or Parquet, checked once.

One sample k per row: ``u[k]`` (the input applied at k), ``y[k]`` (the output measured at k,
before u[k] acts), ``r[k]`` (the reference) and ``w[k]`` (the reference generator's state).

* CSV: a header ``u1..um, y1..yp, r1..rp, w1..wq`` (any order) and an optional ``episode``
  column; the rows of one episode are consecutive, in time order.
* NPZ: arrays ``u, y, r, w`` of shape ``(T, dim)`` (one episode) or ``(episodes, T, dim)``.
* Parquet: the CSV's columns (needs pyarrow: ``pip install -e ".[parquet]"``).

:func:`load_recording` returns a :class:`Recording` of float64 arrays ``(episodes, T, dim)``
or raises :class:`DataError` (one line naming the file and what is wrong): a missing or unknown
column, a ragged row, a value that is not a number, NaN or Inf, episodes of unequal length.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import MsqlInputError

__all__ = ["DataError", "Recording", "load_recording", "SIGNALS", "FORMATS"]

SIGNALS = ("u", "y", "r", "w")
FORMATS = {".csv": "csv", ".npz": "npz", ".parquet": "parquet", ".pq": "parquet"}
_COLUMN = re.compile(r"^([uyrw])([1-9][0-9]*)$")
# The rows are one trajectory: a dropped sample breaks w[k+1] = F w[k] and the plant's own
# dynamics at the gap (the log is then refused for its w residual).
REPAIR = ("repair those samples, or keep only an unbroken stretch of the log without them; dropping "
          "single samples leaves a gap in the trajectory")


class DataError(MsqlInputError):
    """A recorded data file cannot be used as it is (the message names the file and the fix)."""


@dataclass
class Recording:
    """``u (E, T, m)``, ``y (E, T, p)``, ``r (E, T, p)``, ``w (E, T, q)`` float64; ``episodes``:
    the labels of the E episodes (the CSV's ``episode`` values, else 0..E-1); ``path``, ``format``."""

    u: np.ndarray
    y: np.ndarray
    r: np.ndarray
    w: np.ndarray
    episodes: list
    path: str
    format: str

    @property
    def samples(self) -> int:
        """T, the samples per episode."""
        return self.u.shape[1]

    def signal(self, name: str) -> np.ndarray:
        return getattr(self, name)


def load_recording(path: str | Path) -> Recording:
    """Read and check a recorded data file (the format from its suffix, see :data:`FORMATS`)."""
    path = Path(path)
    kind = FORMATS.get(path.suffix.lower())
    if kind is None:
        raise DataError(f"--data {str(path)!r}: unknown file type {path.suffix or '(none)'!r}; give a "
                        ".csv, .npz or .parquet file")
    if not path.is_file():
        raise DataError(f"--data {str(path)!r}: " + ("is a folder" if path.is_dir() else "does not exist"))
    where = f"--data {str(path)!r}"
    if kind == "npz":
        arrays, labels = _read_npz(path, where)
    else:
        table = _read_csv(path, where) if kind == "csv" else _read_parquet(path, where)
        arrays, labels = _from_columns(table, where)
    rec = Recording(*(arrays[s] for s in SIGNALS), episodes=labels, path=str(path), format=kind)
    _check(rec, where)
    return rec


# -- tables (CSV, Parquet): column name -> (values (rows,), file line of each row or None) -------
def _read_csv(path: Path, where: str) -> tuple[dict[str, np.ndarray], list[int] | None]:
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:     # -sig: a spreadsheet's BOM
            rows = list(csv.reader(fh))
    except UnicodeDecodeError as exc:
        raise DataError(f"{where}: not a text file in UTF-8 (byte {exc.start})") from None
    except (OSError, csv.Error) as exc:
        raise DataError(f"{where}: cannot be read ({getattr(exc, 'strerror', None) or exc})") from None
    lines = [i + 1 for i, row in enumerate(rows) if row]        # blank lines carry no sample
    rows = [row for row in rows if row]
    if not rows:
        raise DataError(f"{where}: the file is empty; expected a header u1,...,y1,...,r1,...,w1,...")
    header = [h.strip() for h in rows[0]]
    columns = {name: [] for name in header}
    if len(columns) != len(header):
        dup = next(h for h in header if header.count(h) > 1)
        raise DataError(f"{where}: column {dup!r} appears twice in the header")
    for line, row in zip(lines[1:], rows[1:]):
        if len(row) != len(header):
            raise DataError(f"{where}: line {line} has {len(row)} fields but the header has "
                            f"{len(header)} (a ragged row); every row needs one value per column")
        for name, text in zip(header, row):
            try:
                value = float(text)
            except ValueError:
                raise DataError(f"{where}: line {line}, column {name}: {text.strip()!r} is not a "
                                "number") from None
            if not math.isfinite(value):
                raise DataError(f"{where}: line {line}, column {name} is {_finite_name(value)}; the "
                                f"learner needs finite numbers ({REPAIR})")
            columns[name].append(value)
    return {k: np.asarray(v, dtype=float) for k, v in columns.items()}, lines[1:]


def _read_parquet(path: Path, where: str):
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise DataError(f"{where}: reading Parquet needs pyarrow; install it with "
                        "pip install -e \".[parquet]\" (or give a .csv or .npz file)") from None
    try:
        table = pq.read_table(path)
    except Exception as exc:                 # pyarrow's own error types: the file is not Parquet
        raise DataError(f"{where}: not a readable Parquet file ({type(exc).__name__}: "
                        f"{' '.join(str(exc).split())})") from None
    out = {}
    for name in table.column_names:
        col = table.column(name)
        try:
            out[name] = np.asarray(col.to_numpy(zero_copy_only=False), dtype=float)   # nulls -> NaN
        except (TypeError, ValueError):
            raise DataError(f"{where}: column {name} is of type {col.type}, not numbers") from None
    return out, None


def _from_columns(table, where: str) -> tuple[dict[str, np.ndarray], list]:
    """The signals ``(E, T, dim)`` of a table, split into episodes by its ``episode`` column."""
    columns, lines = table
    dims: dict[str, dict[int, str]] = {s: {} for s in SIGNALS}
    for name in columns:
        match = _COLUMN.match(name)
        if match:
            dims[match.group(1)][int(match.group(2))] = name
        elif name != "episode":
            raise DataError(f"{where}: column {name!r} is not one of u1..um, y1..yp, r1..rp, w1..wq, "
                            "episode")
    for s in SIGNALS:
        if not dims[s]:
            raise DataError(f"{where}: no {s} column; expected {_meaning(s)} as columns {s}1, {s}2, ...")
        gap = next((i for i in range(1, max(dims[s]) + 1) if i not in dims[s]), None)
        if gap is not None:
            raise DataError(f"{where}: column {s}{gap} is missing (the file has {s}{max(dims[s])})")
    values = {s: np.stack([columns[dims[s][i]] for i in sorted(dims[s])], -1) for s in SIGNALS}
    if "episode" not in columns:
        return {s: v[None] for s, v in values.items()}, [0]
    labels, starts = _episodes(columns["episode"], lines, where)
    bounds = [*starts, len(columns["episode"])]
    sizes = [b - a for a, b in zip(bounds, bounds[1:])]
    if len(set(sizes)) > 1:
        short = int(np.argmin(sizes))
        raise DataError(f"{where}: episode {labels[short]} has {sizes[short]} samples but episode "
                        f"{labels[int(np.argmax(sizes))]} has {max(sizes)}; the episodes are learned "
                        "side by side and need equal lengths (cut them to the shortest)")
    split = {s: np.stack([v[a:b] for a, b in zip(bounds, bounds[1:])]) for s, v in values.items()}
    return split, labels


def _episodes(column: np.ndarray, lines, where: str) -> tuple[list, list[int]]:
    """The episode labels in order of appearance and the row where each starts."""
    bad = np.flatnonzero(~np.isfinite(column) | (column != np.round(column)))
    if len(bad):
        i = int(bad[0])
        raise DataError(f"{where}: {_row(i, lines)}, column episode: {column[i]!r} is not an integer label")
    labels, starts = [], []
    for i, value in enumerate(column):
        if not labels or value != labels[-1]:
            if value in labels:
                raise DataError(f"{where}: {_row(i, lines)}: episode {int(value)} appears again after "
                                f"episode {int(labels[-1])}; the rows of one episode must be consecutive")
            labels.append(value)
            starts.append(i)
    return [int(v) for v in labels], starts


def _row(i: int, lines) -> str:
    return f"line {lines[i]}" if lines is not None else f"row {i}"


def _meaning(s: str) -> str:
    return {"u": "the applied input u[k]", "y": "the measured output y[k]", "r": "the reference r[k]",
            "w": "the reference generator's state w[k] (for a constant reference: w1 = 1)"}[s]


# -- NPZ ---------------------------------------------------------------------------------------
def _read_npz(path: Path, where: str) -> tuple[dict[str, np.ndarray], list]:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise DataError(f"{where}: not a readable NPZ file ({' '.join(str(exc).split())})") from None
    for name in arrays:
        if name not in SIGNALS:
            raise DataError(f"{where}: array {name!r} is not one of u, y, r, w")
    missing = [s for s in SIGNALS if s not in arrays]
    if missing:
        raise DataError(f"{where}: no array {missing[0]!r}; expected {_meaning(missing[0])} of shape "
                        "(T, dim) or (episodes, T, dim)")
    out = {}
    for s in SIGNALS:
        a = arrays[s]
        if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
            raise DataError(f"{where}: array {s!r} holds {a.dtype}, not real numbers")
        if a.ndim not in (2, 3) or 0 in a.shape:
            raise DataError(f"{where}: array {s!r} has shape {a.shape}; expected (T, dim) or "
                            "(episodes, T, dim)")
        out[s] = np.asarray(a, dtype=float) if a.ndim == 3 else np.asarray(a, dtype=float)[None]
    if len({a.ndim for a in arrays.values()}) > 1:
        raise DataError(f"{where}: the arrays mix (T, dim) and (episodes, T, dim) shapes ("
                        + ", ".join(f"{s} {arrays[s].shape}" for s in SIGNALS) + ")")
    lead = {s: out[s].shape[:2] for s in SIGNALS}
    if len(set(lead.values())) > 1:
        raise DataError(f"{where}: the arrays disagree on episodes and samples (" + ", ".join(
            f"{s} {arrays[s].shape}" for s in SIGNALS) + "); each needs the same leading dimensions")
    return out, list(range(out["u"].shape[0]))


# -- checks common to every format -------------------------------------------------------------
def _check(rec: Recording, where: str) -> None:
    if rec.r.shape[-1] != rec.y.shape[-1]:
        raise DataError(f"{where}: r has {rec.r.shape[-1]} column(s) but y has {rec.y.shape[-1]}; the "
                        "reference r[k] has one entry per output")
    for s in SIGNALS:
        a = rec.signal(s)
        bad = np.argwhere(~np.isfinite(a))
        if len(bad):
            e, k, c = (int(v) for v in bad[0])
            more = f" ({len(bad)} such values)" if len(bad) > 1 else ""
            raise DataError(f"{where}: {s}{c + 1} at sample {k} of episode {rec.episodes[e]} is "
                            f"{_finite_name(a[e, k, c])}{more}; the learner needs finite numbers "
                            f"({REPAIR})")


def _finite_name(v: float) -> str:
    return "NaN" if math.isnan(v) else ("Inf" if v > 0 else "-Inf")
