"""``python -m torch_msql.train``: kept as the paper's entry point; the same as ``torch-msql train``."""

from .run.experiment import run_experiment
from .run.train_command import main

__all__ = ["main", "run_experiment"]

if __name__ == "__main__":
    raise SystemExit(main())
