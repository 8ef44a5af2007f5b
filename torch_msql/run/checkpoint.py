"""No run lost: a checkpoint after every completed iteration, and a graceful stop on a signal.

``<run>/checkpoint.pt`` holds everything a run needs to go on exactly where it stopped: the
learner's :meth:`state_dict` (H, K, flags, the behaviour trajectory's state and step k that key
the probing, the per-episode monitor), the noise's step counters, the history of iterations and the
learning time so far, plus a fingerprint of the resolved config. It is written atomically
(temporary file, then rename) and read with ``torch.load(weights_only=True)``: tensors and plain
containers only, never arbitrary pickles.

The history grows by one record per iteration, so it is not in ``checkpoint.pt`` (rewriting it
every iteration cost iterations^2 x episodes): each new record is appended as one JSON line to
``<run>/history.jsonl`` (flushed and synced) before the checkpoint that counts it is renamed
into place. The checkpoint holds the number of records it covers; on resume the file is read up
to that count, so a record appended by an iteration whose checkpoint never landed is dropped
(and cut off the file by the next save). Two fsyncs an iteration, both kept: the appended lines
before the checkpoint's rename (a checkpoint on disk never counts lines that are not), and the
checkpoint's temporary file before its rename (a crash leaves the old checkpoint or the new
one, never a torn one). Each syncs only what that iteration wrote (a line, a few MB).

A large tensor whose elements all hold the same bits (the monitor's direction vectors of a sweep
where none are undetermined or weak: zeros) is saved as one element expanded to its shape
(stride 0) and made contiguous again on load: the same values, shape and dtype, a few bytes on
disk. Snapshots hold them so (:func:`snapshot` compacts while it
copies, :func:`load_checkpoint` keeps them as saved) and :func:`restore` expands them again.

:class:`GracefulStop` turns the first SIGINT (Ctrl-C) or SIGTERM into a request to stop after
the iteration in progress; a second one interrupts at once (:class:`~.exits.StopNow`).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import signal
import sys
import threading
from pathlib import Path

import torch

from ..errors import ConfigError
from ..formatting import record_json, yaml_text
from .exits import EXIT_CODES, StopNow
from .rundir import atomic_write_bytes

__all__ = ["CHECKPOINT", "HISTORY", "FORMAT", "config_fingerprint", "snapshot", "save_checkpoint",
           "load_checkpoint", "restore", "GracefulStop", "EXIT_CODES"]

CHECKPOINT = "checkpoint.pt"
HISTORY = "history.jsonl"
# 3: keyed draws (probing and noise carry step counters, not generator states) and the history
# outside, in history.jsonl. Older checkpoints hold generator states the keyed draws cannot go on
# from, so they are refused with the format's name.
FORMAT = 3


def config_fingerprint(config: dict) -> str:
    """sha256 of the resolved config (key order does not matter)."""
    return hashlib.sha256(yaml_text(config, sort_keys=True).encode()).hexdigest()


def _map_tensors(fn, obj):
    """``obj`` with ``fn`` applied to every tensor in its nested dicts, lists and tuples."""
    if isinstance(obj, torch.Tensor):
        return fn(obj)
    if isinstance(obj, dict):
        return {k: _map_tensors(fn, v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_map_tensors(fn, v) for v in obj)
    return obj


def _clone(obj):
    """Deep copy of nested containers of tensors (a state_dict shares the learner's tensors), the
    constant ones compacted (:func:`_compact`: one element copied, not all of them)."""
    def copy(t):
        t = t.detach()
        small = _compact(t)
        return small if small is not t else t.clone()
    return _map_tensors(copy, obj)


# tensors of at least this many bytes are checked for a single repeated value (smaller ones cost
# more to check than to write)
_COMPACT_BYTES = 1 << 16
_BITS = {1: torch.uint8, 2: torch.int16, 4: torch.int32, 8: torch.int64}


def _compact(t: torch.Tensor) -> torch.Tensor:
    """``t`` if it is small, not contiguous or not constant; else, its elements bitwise equal, a
    copy of its first element expanded to its shape: torch.save then writes one element (NaN and
    -0.0 kept as they are, since the bits are compared)."""
    bits = _BITS.get(t.element_size())
    if t.numel() * t.element_size() < _COMPACT_BYTES or bits is None or not t.is_contiguous():
        return t
    flat = t.reshape(-1).view(bits)
    sample = flat[::max(1, flat.numel() // 64)]              # most tensors fail here, cheaply
    if not bool((sample == flat[0]).all()) or not bool((flat == flat[0]).all()):
        return t
    return t.reshape(-1)[:1].clone().reshape([1] * t.dim()).expand(t.shape)


def _expand(obj):
    """Undo :func:`_compact` in nested containers: tensors with a zero stride made contiguous, so
    the learner gets tensors it can write into (a snapshot holds no other: :func:`_clone` copies
    an expanded tensor of a state_dict contiguous)."""
    return _map_tensors(lambda t: t.contiguous() if 0 in t.stride() and t.numel() > 1 else t, obj)


def snapshot(fingerprint: str, learner, problem, history: list, elapsed: float) -> dict:
    """Everything needed to continue the run after the iteration just completed
    (``fingerprint``: :func:`config_fingerprint` of the run's config)."""
    noise = getattr(problem, "noise", None)
    return {
        "format": FORMAT, "config_sha256": fingerprint,
        "iteration": int(learner.iteration), "learner": _clone(learner.state_dict()),
        "noise": None if noise is None else _clone(noise.state_dict()),
        # the records themselves go to history.jsonl (save_checkpoint); they are never changed
        # after their iteration, so a shallow copy of the list is the history at this point
        "history": list(history), "history_len": len(history), "elapsed": float(elapsed),
    }


def _history_lines(path: Path) -> list[bytes]:
    """The complete lines of ``path`` (none if it does not exist); a torn last line is left out."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return []
    return data.split(b"\n")[:-1]


def _stamp(path: Path) -> tuple[int, int] | None:
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_size, st.st_mtime_ns


# history file -> (records in it, its size and mtime then): the next save appends without
# reading the file again while neither has changed
_WRITTEN: dict[str, tuple[int, tuple[int, int] | None]] = {}


def _append_history(run_dir: Path, history: list) -> None:
    """Make ``run_dir/history.jsonl`` hold exactly the records of ``history``, one JSON line each,
    appending only the new ones. A file found holding anything else (a record of an iteration
    whose checkpoint never landed, a torn line) is cut back to the records that match first."""
    path = run_dir / HISTORY
    key, stamp = str(path.absolute()), _stamp(path)
    known = _WRITTEN.get(key)
    if stamp is None:
        count = 0
    elif known is not None and known[1] == stamp:
        count = known[0]
    else:                     # first save of this process (a resume): keep what matches
        data = path.read_bytes()
        lines = data.split(b"\n")
        count = 0
        while count < min(len(lines) - 1, len(history)) and lines[count] == record_json(history[count]).encode():
            count += 1
        if count != len(lines) - 1 or not data.endswith(b"\n"):
            atomic_write_bytes(path, b"".join(line + b"\n" for line in lines[:count]))
    new = history[count:]
    if new:
        with open(path, "ab") as fh:
            fh.write("".join(record_json(record) + "\n" for record in new).encode())
            fh.flush()
            os.fsync(fh.fileno())
    _WRITTEN[key] = (len(history), _stamp(path))


def save_checkpoint(run_dir: str | Path, snap: dict) -> None:
    """Append the history's new records to ``history.jsonl``, then write ``checkpoint.pt``
    (atomically) with everything else."""
    run_dir = Path(run_dir)
    _append_history(run_dir, snap["history"])
    buffer = io.BytesIO()
    torch.save({k: v for k, v in snap.items() if k != "history"}, buffer)
    atomic_write_bytes(run_dir / CHECKPOINT, buffer.getvalue())


def _load_history(run_dir: Path, snap: dict) -> list:
    """The records a checkpoint covers: it counts the lines of ``history.jsonl`` that belong to it."""
    count = int(snap["history_len"])
    lines = _history_lines(run_dir / HISTORY)
    if len(lines) < count:
        raise ConfigError(f"--resume: {str(run_dir / HISTORY)!r} holds {len(lines)} records but the "
                          f"checkpoint counts {count}; the run folder is incomplete")
    try:
        return [json.loads(line) for line in lines[:count]]
    except ValueError as exc:
        raise ConfigError(f"--resume: {str(run_dir / HISTORY)!r} cannot be read ({exc})") from None


def load_checkpoint(run_dir: str | Path, config: dict) -> dict:
    """The run's checkpoint (every run writes one, for iteration 0, with its config.yaml)."""
    path = Path(run_dir) / CHECKPOINT
    if not path.is_file():
        raise ConfigError(f"--resume: {str(Path(run_dir))!r} holds no {CHECKPOINT}, so there is nothing "
                          "to go on from")
    try:
        snap = torch.load(path, map_location="cpu", weights_only=True)      # compact, as saved
    except Exception as exc:  # a truncated or foreign file; weights_only refuses pickled code
        raise ConfigError(f"--resume: {str(path)!r} cannot be read as a checkpoint "
                          f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    if not isinstance(snap, dict) or snap.get("format") != FORMAT:
        raise ConfigError(f"--resume: {str(path)!r} is not a torch_msql checkpoint of format {FORMAT}")
    if snap.get("config_sha256") != config_fingerprint(config):
        raise ConfigError(f"--resume: {str(Path(run_dir) / 'config.yaml')!r} was changed after the run "
                          "started; resume needs the config it ran with (start a new run instead)")
    snap["history"] = _load_history(Path(run_dir), snap)
    snap["format"], snap["history_len"] = FORMAT, len(snap["history"])
    return snap


def _to_like(value, ref):
    """``value`` (loaded on the CPU) moved to the devices of the matching entries of ``ref``."""
    if isinstance(value, torch.Tensor) and isinstance(ref, torch.Tensor):
        return value.to(ref.device)
    if isinstance(value, dict) and isinstance(ref, dict):
        return {k: _to_like(v, ref.get(k)) for k, v in value.items()}
    if isinstance(value, (list, tuple)) and isinstance(ref, (list, tuple)) and len(value) == len(ref):
        return type(value)(_to_like(v, r) for v, r in zip(value, ref))
    return value


def restore(snap: dict, learner, problem) -> tuple[list, float]:
    """Put a checkpoint back into a freshly built learner; returns (history, elapsed)."""
    current = learner.state_dict()
    sd = _to_like(_expand(snap["learner"]), current)
    for key in ("H", "K"):
        if tuple(sd[key].shape) != tuple(current[key].shape):
            raise ConfigError(f"--resume: the checkpoint holds {key} of shape {tuple(sd[key].shape)} "
                              f"but the config gives {tuple(current[key].shape)}; it belongs to another run")
    learner.load_state_dict(sd)
    noise = getattr(problem, "noise", None)
    if noise is not None and snap["noise"] is not None:
        noise.load_state_dict(_expand(snap["noise"]))
    return list(snap["history"]), float(snap["elapsed"])


class GracefulStop:
    """Context manager: the first SIGINT/SIGTERM sets :attr:`requested` (the signal's name), the
    second raises :class:`~.exits.StopNow`. Handlers are installed only in the main thread and the
    previous ones are put back on exit."""

    SIGNALS = ("SIGINT", "SIGTERM")

    def __init__(self, echo: bool = True):
        self.requested: str | None = None
        self.echo = echo
        self._previous = {}

    def _handle(self, signum, frame):
        name = signal.Signals(signum).name
        if self.requested is not None:
            raise StopNow(name)
        self.requested = name
        if self.echo:
            print(f"{name}: stopping after the iteration in progress (again to stop at once)",
                  file=sys.stderr)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for name in self.SIGNALS:
                sig = getattr(signal, name)
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()
        return False
