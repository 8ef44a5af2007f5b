"""``python -m torch_msql.fit``: learn from a recorded log; the same as ``torch-msql fit``."""

from .run.fit import fit_recording, main

__all__ = ["fit_recording", "main"]

if __name__ == "__main__":
    raise SystemExit(main())
