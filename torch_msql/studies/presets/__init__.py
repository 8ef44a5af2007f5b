"""The configs the studies run by default, shipped inside the package so that ``torch-msql
compare``, ``torch-msql noise-study`` and the report's
table (c') work from an installed wheel. Each file here is a
symbolic link to the file of the same name in configs/ (one copy in git; the wheel build copies
the target)."""

from __future__ import annotations

from importlib import resources

from ...run.config import apply_overrides, load_config
from ...run.exits import config_from_args

__all__ = ["NAMES", "config_or_preset", "load_preset"]

NAMES = ("paper", "unstable", "critic", "critic_gamma09", "bptt", "bptt_gamma09", "hybrid_unstable")


def load_preset(name: str) -> dict:
    """The resolved config ``presets/<name>.yaml``."""
    if name not in NAMES:
        raise KeyError(f"no preset {name!r}; the presets are {', '.join(NAMES)}")
    with resources.as_file(resources.files(__name__) / f"{name}.yaml") as path:
        return load_config(path)


def config_or_preset(args, name: str) -> dict:
    """A study's base config from the shared options: ``--config`` with the ``--set`` overrides
    applied (:func:`~torch_msql.run.exits.config_from_args`), or without --config the preset
    ``name`` with them."""
    if args.config is not None:
        return config_from_args(args)
    preset = load_preset(name)
    return apply_overrides(preset, args.overrides) if args.overrides else preset
