"""torch's intra-op threads: the command line's default of 1, for the Python API as well.

The small batched matrices of a run are 2-7x slower with 2 threads than with 1 (OpenMP barriers,
torch and OpenBLAS oversubscribing the cores; benchmarks/bench_threads.py). The command line sets
the config's ``threads`` (default 1) at start-up (:func:`set_threads`). A learner built through
the Python API applies the same default once per process (:func:`default_threads`), unless the
threads were chosen already: by :func:`set_threads`, by ``torch.set_num_threads`` after
torch_msql was imported, or by ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` in the environment.
"""

from __future__ import annotations

import os

import torch

__all__ = ["DEFAULT_THREADS", "set_threads", "default_threads"]

DEFAULT_THREADS = 1
ENVIRONMENT = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")
_AT_IMPORT = torch.get_num_threads()     # a different count later: the user set it
_chosen = False


def set_threads(threads: int) -> None:
    """Intra-op threads for this process (0: leave torch's default); the choice is final for
    :func:`default_threads`."""
    global _chosen
    _chosen = True
    if threads and threads != torch.get_num_threads():
        torch.set_num_threads(threads)


def default_threads() -> None:
    """:data:`DEFAULT_THREADS`, the first time a learner is built, unless already chosen."""
    global _chosen
    if _chosen:
        return
    _chosen = True
    if any(os.environ.get(name) for name in ENVIRONMENT) or torch.get_num_threads() != _AT_IMPORT:
        return
    torch.set_num_threads(DEFAULT_THREADS)
