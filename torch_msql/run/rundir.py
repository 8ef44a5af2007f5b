"""Run directories under runs/: fresh names, no overwriting, atomic writes."""

from __future__ import annotations

import json
import os
import re
import tempfile
import time
from pathlib import Path

from ..errors import ConfigError
from ..formatting import json_text

__all__ = ["new_run_dir", "claim_run_dir", "discard_run_dir", "atomic_write_text", "atomic_write_bytes",
           "atomic_write_json", "safe_name"]


def safe_name(name: str) -> str:
    """A run name that cannot leave runs/: letters, digits, '.', '_' and '-' only."""
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "run"
    return cleaned[:80]


def _unusable(path: Path, exc: OSError, what: str) -> ConfigError:
    reason = exc.strerror or type(exc).__name__
    if isinstance(exc, (NotADirectoryError, FileExistsError)):
        reason = "a file is in the way"
    return ConfigError(f"{what}: cannot create {str(path)!r} ({reason}); choose another folder")


def _check_writable(path: Path, what: str) -> None:
    """A probe file, made and removed: the permissions as the file system applies them
    (os.access says yes to root on a read-only mount)."""
    try:
        fd, probe = tempfile.mkstemp(dir=path, prefix=".write-test.")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ConfigError(f"{what}: {str(path)!r} is not writable ({exc.strerror or type(exc).__name__}); "
                          "choose another folder") from None


def new_run_dir(name: str, root: str | Path = "runs") -> Path:
    """``root/<name>-<YYYYmmdd-HHMMSS>[-i]``, created empty and never an existing folder."""
    root = Path(root)
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _unusable(root, exc, "run folder root") from None
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = f"{safe_name(name)}-{stamp}"
    for i in range(1000):
        path = root / (base if i == 0 else f"{base}-{i}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        except OSError as exc:
            raise _unusable(path, exc, f"run folder under {str(root)!r} (or choose --run-dir)") from None
        _check_writable(path, "run folder")
        return path
    raise ConfigError(f"no free run folder name under {str(root)!r} for {base}; choose --run-dir")


def claim_run_dir(path: str | Path, option: str = "--run-dir") -> Path:
    """Use ``path`` as the run folder: it may not exist yet or be empty, never hold files.
    Refused (:class:`ConfigError` naming ``option``, nothing made) when it cannot be created or
    written."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{option}: {str(path)!r} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()):
        raise ConfigError(f"{option}: {str(path)!r} is not empty; nothing was written. Choose a new "
                          f"folder, or leave {option} out for a fresh one under runs/")
    existed = path.is_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _unusable(path, exc, option) from None
    try:
        _check_writable(path, option)
    except ConfigError:
        if not existed:
            path.rmdir()
        raise
    return path


def discard_run_dir(path: str | Path, keep_folder: bool) -> None:
    """Undo a run folder that never started or was refused while running: the files written
    into it (TensorBoard's too), and the folder itself unless it was there before
    (``keep_folder``). Only ever called on a folder found empty."""
    path = Path(path)
    for name in ("config.yaml", "checkpoint.pt", "history.jsonl"):
        (path / name).unlink(missing_ok=True)
    for events in path.glob("events.out.tfevents.*"):
        events.unlink(missing_ok=True)
    if not keep_folder:
        try:
            path.rmdir()
        except OSError:         # something else appeared in it: leave it
            pass


def _atomic_write(path: str | Path, data: str | bytes) -> None:
    """Write to a temporary file beside ``path``, then rename it over: readers never see half."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        # mkstemp makes 0600 files; give results the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "wb" if isinstance(data, bytes) else "w") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    _atomic_write(path, text)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """:func:`atomic_write_text` for bytes (checkpoints)."""
    _atomic_write(path, data)


def atomic_write_json(path: str | Path, obj, *, compact: bool = False) -> None:
    """``compact``: one line per top-level entry (:func:`~torch_msql.formatting.json_text`, fast
    for results of many episodes) instead of every value on a line of its own."""
    atomic_write_text(path, json_text(obj) if compact else json.dumps(obj, indent=1, allow_nan=True) + "\n")
