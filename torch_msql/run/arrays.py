"""Config values as batched tensors, with the episode-count and shape checks every section shares."""

from __future__ import annotations

import numpy as np
import torch

from ..errors import ConfigError

__all__ = ["batched", "list_sizes", "common_batch", "check_shape"]


def batched(value, ndim: int, key: str, like) -> torch.Tensor:
    """A config matrix (ndim 2) or vector (ndim 1), with an optional leading episode list."""
    t = torch.as_tensor(np.array(value, dtype=float), **like)
    return t if t.dim() == ndim + 1 else t.unsqueeze(0)


def list_sizes(section: dict, keys, prefix: str) -> dict[str, int]:
    """The episodes each of ``keys`` of a config section gives: a list's length, else 1."""
    return {f"{prefix}{k}": len(section[k]) if isinstance(section[k], list) else 1 for k in keys}


def common_batch(sizes: dict[str, int]) -> int:
    batch = max(sizes.values())
    for key, size in sizes.items():
        if size not in (1, batch):
            others = ", ".join(f"{k}: {v}" for k, v in sizes.items() if v > 1)
            raise ConfigError(f"{key}: gives {size} episodes but others give {batch} ({others}); "
                              "lists must have one entry per episode or a single entry")
    return batch


def check_shape(t: torch.Tensor, expected: tuple, key: str, meaning: str):
    if tuple(t.shape[1:]) != expected:
        raise ConfigError(f"{key}: expected shape {expected} ({meaning}), got {tuple(t.shape[1:])}")
