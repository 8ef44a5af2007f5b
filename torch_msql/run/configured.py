"""A config run from Python, as ``torch-msql train`` runs it: :func:`run_config` and
:func:`problem_from_config` (the public doors for a config dict or YAML file; the command line
is a client of the same code)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..system.problem import TrackingProblem
from .build import build_problem
from .config import apply_overrides, load_config
from .experiment import run_experiment
from .result import Result
from .rundir import new_run_dir

__all__ = ["run_config", "problem_from_config"]


def _resolved(config: dict | str | Path, overrides) -> dict:
    raw = load_config(config) if isinstance(config, (str, Path)) else config
    return apply_overrides(raw, overrides)


def run_config(config: dict | str | Path, run_dir: str | Path | None = None, *, root: str | Path = "runs",
               overrides: dict[str, Any] | list[str] | None = None, echo: bool = False) -> Result:
    """Run a config end to end, as ``torch-msql train --config`` does, and return its result.

    The run folder (result.json, config.yaml, the checkpoint, the TensorBoard log, the figures)
    is written as the command line writes it; a config or plant that is refused leaves nothing
    behind.

    Parameters
    ----------
    config : dict or str or Path
        A config (raw or resolved; checked by the schema) or the path of a YAML file.
    run_dir : str or Path, optional
        The run folder (new or empty); default a fresh ``root/<name>-<time>``.
    root : str or Path
        Where the fresh run folder goes.
    overrides : dict or list of str, optional
        Dotted keys to set, ``{"learner.beta": 0}`` or ``["learner.beta=0"]`` (the command line's
        ``--set``).
    echo : bool
        Print the progress and the summary, as the command line does.

    Returns
    -------
    Result
        The run's result (:meth:`Result.load` of its folder).

    Raises
    ------
    MsqlInputError
        A config, plant or setting that is refused (one line naming it; nothing written).
    """
    config = _resolved(config, overrides)
    if run_dir is not None:
        run_dir = Path(run_dir)
        run_experiment(config, run_dir, root=root, echo=echo)
        return Result.load(run_dir)
    # the fresh folder is made here to know its name; the folders made for it (root and its
    # missing parents) go again where the run is refused before it writes anything
    made = [p for p in (Path(root), *Path(root).parents) if not p.exists()]
    run_dir = new_run_dir(config["name"], root)
    try:
        run_experiment(config, run_dir, root=root, echo=echo)
    except BaseException:
        for folder in (run_dir, *made):
            if folder.is_dir() and not any(folder.iterdir()):
                folder.rmdir()
        raise
    return Result.load(run_dir)


def problem_from_config(config: dict | str | Path, overrides: dict[str, Any] | list[str] | None = None
                        ) -> TrackingProblem:
    """The tracking problem a config describes (its plant, reference, weights, discount, window),
    checked against the method's assumptions as ``train`` checks it.

    Parameters
    ----------
    config : dict or str or Path
        A config (raw or resolved) or the path of a YAML file.
    overrides : dict or list of str, optional
        Dotted keys to set (as :func:`run_config`).

    Returns
    -------
    TrackingProblem
        Batched over the config's episodes.

    Raises
    ------
    MsqlInputError
        A config or plant that is refused.
    """
    return build_problem(_resolved(config, overrides))
