"""No run lost: a checkpoint after every completed iteration, and a graceful stop on a signal.

``<run>/checkpoint.pt`` holds everything a run needs to go on exactly where it stopped: the
learner's :meth:`state_dict` (H, K, flags, the behaviour trajectory's state and step k that key
the probing, the per-episode monitor), the noise's step counters, the history of iterations and the
learning time so far, plus a fingerprint of the resolved config. It is written atomically
(temporary file, then rename) and read with ``torch.load(weights_only=True)``: tensors and plain
containers only, never arbitrary pickles.

:class:`GracefulStop` turns the first SIGINT (Ctrl-C) or SIGTERM into a request to stop after
the iteration in progress; a second one interrupts at once (:class:`~.exits.StopNow`).
"""

from __future__ import annotations

import hashlib
import io
import json
import signal
import sys
import threading
from pathlib import Path

import torch
import yaml

from ..errors import ConfigError
from .exits import EXIT_CODES, StopNow
from .rundir import atomic_write_bytes

__all__ = ["CHECKPOINT", "FORMAT", "config_fingerprint", "snapshot", "save_checkpoint",
           "load_checkpoint", "restore", "GracefulStop", "EXIT_CODES"]

CHECKPOINT = "checkpoint.pt"
FORMAT = 2          # 2: keyed draws (probing and noise carry step counters, not generator states)


def config_fingerprint(config: dict) -> str:
    """sha256 of the resolved config (key order does not matter)."""
    return hashlib.sha256(yaml.safe_dump(config, sort_keys=True).encode()).hexdigest()


def _clone(obj):
    """Deep copy of nested containers of tensors (a state_dict shares the learner's tensors)."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().clone()
    if isinstance(obj, dict):
        return {k: _clone(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_clone(v) for v in obj)
    return obj


def snapshot(fingerprint: str, learner, problem, history: list, elapsed: float) -> dict:
    """Everything needed to continue the run after the iteration just completed
    (``fingerprint``: :func:`config_fingerprint` of the run's config)."""
    noise = getattr(problem, "noise", None)
    return {
        "format": FORMAT, "config_sha256": fingerprint,
        "iteration": int(learner.iteration), "learner": _clone(learner.state_dict()),
        "noise": None if noise is None else _clone(noise.state_dict()),
        # JSON text: saved every iteration, a growing list of floats pickles slowly
        "history": json.dumps(history), "elapsed": float(elapsed),
    }


def save_checkpoint(run_dir: str | Path, snap: dict) -> None:
    buffer = io.BytesIO()
    torch.save(snap, buffer)
    atomic_write_bytes(Path(run_dir) / CHECKPOINT, buffer.getvalue())


def load_checkpoint(run_dir: str | Path, config: dict) -> dict:
    """The run's checkpoint (every run writes one, for iteration 0, with its config.yaml)."""
    path = Path(run_dir) / CHECKPOINT
    if not path.is_file():
        raise ConfigError(f"--resume: {str(Path(run_dir))!r} holds no {CHECKPOINT}, so there is nothing "
                          "to go on from")
    try:
        snap = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated or foreign file; weights_only refuses pickled code
        raise ConfigError(f"--resume: {str(path)!r} cannot be read as a checkpoint "
                          f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    if not isinstance(snap, dict) or snap.get("format") != FORMAT:
        raise ConfigError(f"--resume: {str(path)!r} is not a torch_msql checkpoint of format {FORMAT}")
    if snap.get("config_sha256") != config_fingerprint(config):
        raise ConfigError(f"--resume: {str(Path(run_dir) / 'config.yaml')!r} was changed after the run "
                          "started; resume needs the config it ran with (start a new run instead)")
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
    sd = _to_like(snap["learner"], current)
    for key in ("H", "K"):
        if tuple(sd[key].shape) != tuple(current[key].shape):
            raise ConfigError(f"--resume: the checkpoint holds {key} of shape {tuple(sd[key].shape)} "
                              f"but the config gives {tuple(current[key].shape)}; it belongs to another run")
    learner.load_state_dict(sd)
    noise = getattr(problem, "noise", None)
    if noise is not None and snap["noise"] is not None:
        noise.load_state_dict(snap["noise"])
    return json.loads(snap["history"]), float(snap["elapsed"])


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
