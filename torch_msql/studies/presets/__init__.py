"""The configs the studies run by default, shipped inside the package so that ``torch-msql
compare``, ``torch-msql noise-study`` and the report's
table (c') work from an installed wheel. Each file here is a
symbolic link to the file of the same name in configs/ (one copy in git; the wheel build copies
the target)."""

from __future__ import annotations

from importlib import resources

from ...run.config import load_config

__all__ = ["NAMES", "load_preset"]

NAMES = ("paper", "unstable", "critic", "critic_gamma09", "bptt", "bptt_gamma09", "hybrid_unstable")


def load_preset(name: str) -> dict:
    """The resolved config ``presets/<name>.yaml``."""
    if name not in NAMES:
        raise KeyError(f"no preset {name!r}; the presets are {', '.join(NAMES)}")
    with resources.as_file(resources.files(__name__) / f"{name}.yaml") as path:
        return load_config(path)
