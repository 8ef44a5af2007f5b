"""Where a study writes: its ``--out`` folder, which may hold other files (docs/ holds every
study's), but whose files this study overwrites only when they are its own earlier outputs.

A study's outputs are recognised by its Markdown file: present and starting with the study's
title line, the folder holds an earlier run of the same study, and its listed outputs may be
replaced; any of them present without that, and nothing is written.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import MsqlInputError

__all__ = ["OutputError", "claim_outputs"]


class OutputError(MsqlInputError):
    """``--out`` cannot take the study's files (CLI exit status 2)."""


def claim_outputs(out: str | Path, markdown: str, title: str, others: tuple[str, ...] = ()) -> Path:
    """Create ``out`` if needed and check that the study may write ``markdown`` and ``others``
    (names relative to ``out``; a name ending in ``/`` is a folder of the study's files) there.
    Raises :class:`OutputError` naming the problem; returns ``out`` as a Path."""
    out = Path(out)
    for parent in (out, *out.parents):
        if parent.exists() and not parent.is_dir():
            raise OutputError(f"--out: {str(parent)!r} is a file, not a folder; nothing was written")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"--out: cannot create {str(out)!r} ({exc.strerror}); nothing was written") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise OutputError(f"--out: {str(out)!r} is not writable; nothing was written")
    md = out / markdown
    present = [name for name in (markdown, *others) if (out / name.rstrip("/")).exists()]
    if not present:
        return out
    if not md.is_file() or not _starts_with(md, title):
        raise OutputError(f"--out: {str(out / present[0].rstrip('/'))!r} exists and is not an output of this "
                          f"study ({markdown} with the title {title!r} is not there); nothing was written. "
                          "Choose another folder")
    for name in present:
        path = out / name.rstrip("/")
        if name.endswith("/") != path.is_dir() or not os.access(path, os.W_OK):
            raise OutputError(f"--out: {str(path)!r} cannot be replaced; nothing was written")
    return out


def _starts_with(path: Path, title: str) -> bool:
    try:
        with open(path, encoding="utf-8") as fh:
            return fh.readline().startswith(title)
    except (OSError, UnicodeDecodeError):
        return False
