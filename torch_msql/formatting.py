"""Numbers for JSON and for text, written one way in every layer: a value that is not finite
(NaN, Inf) or missing (None) is ``null`` in JSON and ``n/a`` in text."""

from __future__ import annotations

import math

import torch

__all__ = ["json_floats", "fmt_number"]


def json_floats(t: torch.Tensor) -> list | float | None:
    """A tensor as nested lists of floats of the same shape, NaN and Inf as None (strict JSON)."""
    def clean(v):
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v if math.isfinite(v) else None
    return clean(t.detach().cpu().double().tolist())


def fmt_number(v: float | None, spec: str = ".3g") -> str:
    """``format(v, spec)``, or ``n/a`` for None, NaN and Inf."""
    return "n/a" if v is None or not math.isfinite(v) else format(v, spec)
