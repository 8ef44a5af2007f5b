"""Refuse, before anything runs or is written, a config whose data would not fit in memory.

Each iteration holds ``learner.samples`` rows of ``l(l+1)/2`` features per episode (the
least-squares matrix) and the rollouts they come from. On configs/paper.yaml with 20000 rows the
peak resident memory of one iteration grew by 27 times the least-squares matrix (window_start)
and 12 times (every_step), so the estimate is ``DATA_FACTOR x rows x features x episodes x
bytes per number``; a run whose estimate exceeds :data:`MAX_DATA_BYTES` is refused with the
size it would need (``learner.samples: 1e9`` on the paper's plant would need about 7 TB).
"""

from __future__ import annotations

from ..errors import ConfigError
from ..learning.features import num_features

__all__ = ["MAX_DATA_BYTES", "DATA_FACTOR", "check_data_size"]

MAX_DATA_BYTES = 8 * 1024 ** 3     # 8 GiB: more than that is a typo, not an experiment
DATA_FACTOR = 32                   # measured peak / least-squares matrix, rounded up (see above)


def _size(nbytes: float) -> str:
    for unit in ("bytes", "kB", "MB", "GB", "TB", "PB"):
        if nbytes < 1000 or unit == "PB":
            return f"{nbytes:.3g} {unit}"
        nbytes /= 1000
    return ""


def check_data_size(config: dict, problem) -> None:
    """Raise :class:`ConfigError` when one iteration's data would need more than the limit."""
    rows, batch = config["learner"]["samples"], problem.batch
    features = num_features(problem.nz)
    itemsize = problem.x0.element_size()
    need = DATA_FACTOR * rows * features * batch * itemsize
    if need > MAX_DATA_BYTES:
        raise ConfigError(
            f"learner.samples: {rows} rows x {features} features x {batch} episodes x {itemsize} "
            f"bytes would need about {_size(need)} of memory per iteration ({DATA_FACTOR} times its "
            f"least-squares matrix), above the limit of {_size(MAX_DATA_BYTES)} "
            "(torch_msql.run.limits.MAX_DATA_BYTES); use fewer rows or episodes")
