"""Counter-based random draws keyed per episode: the numbers of episode i depend only on
(seed, stream, i, step), never on the batch size or on how the episodes are sharded.

Each draw hashes its key with the splitmix64 finalizer (in NumPy's uint64, which wraps: the bits
match the reference implementation on Python integers, tests/run/test_sharded.py; NumPy, not
torch, because the keys are a few words per step and torch's per-op overhead on tiny tensors
made the hashing most of a noisy run's collection, benchmarks/noise_reuse.py's runs), takes
the top 53 bits as a uniform in (0, 1] and turns each pair of uniforms into two N(0, 1) by
Box-Muller. The work is O(batch x draws per episode), elementwise, with no state to
carry: a checkpoint only needs the step counters of the caller.
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["STREAMS", "keyed_bits", "keyed_uniform", "keyed_normal"]

# One stream per consumer, so that the probing, the noise and the evaluation windows never
# share numbers even under the same seed.
STREAMS = {"probing": 1, "measurement": 2, "process": 3, "windows": 4}

_MASK64 = (1 << 64) - 1


_GOLDEN, _M1, _M2 = np.uint64(0x9E3779B97F4A7C15), np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)


def _mix(z: np.ndarray) -> np.ndarray:
    """splitmix64 of uint64 words: add the golden gamma, then its finalizer (a bijection)."""
    z = z + _GOLDEN
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


def _words(seed: int, stream: int, episodes: torch.Tensor, step, count: int) -> np.ndarray:
    """:func:`keyed_bits` as uint64 words ``(batch, *S, count)``."""
    steps = step.cpu().numpy() if isinstance(step, torch.Tensor) else np.asarray(step)
    steps = steps.astype(np.int64).view(np.uint64)          # negative steps wrap as int64 would
    ep = episodes.cpu().numpy().astype(np.int64).view(np.uint64)
    with np.errstate(over="ignore"):
        head = _mix(_mix(np.array([seed & _MASK64], dtype=np.uint64)) + np.uint64(stream & _MASK64))
        base = _mix(head + ep).reshape(-1, *([1] * steps.ndim))
        key = _mix(base + steps)                                                    # (batch, *S)
        return _mix(key[..., None] + np.arange(count, dtype=np.uint64))


def keyed_bits(seed: int, stream: int, episodes: torch.Tensor, step, count: int) -> torch.Tensor:
    """``(batch, *S, count)`` int64 words for ``episodes (batch,)`` (global indices) at ``step``
    (an int, S = (); or an int64 tensor of steps of shape S): word j of episode i at step k is a
    hash of (seed, stream, i, k, j) alone, whichever steps are drawn together."""
    return torch.from_numpy(_words(seed, stream, episodes, step, count).view(np.int64))


def keyed_uniform(seed: int, stream: int, episodes: torch.Tensor, step, count: int,
                  dtype=torch.float64) -> torch.Tensor:
    """``(batch, *S, count)`` uniforms in (0, 1]: the top 53 bits of :func:`keyed_bits`, plus one."""
    top = (_words(seed, stream, episodes, step, count) >> _S11) + np.uint64(1)
    return torch.from_numpy(top.astype(np.float64) * 2.0 ** -53).to(dtype)


def keyed_normal(seed: int, stream: int, episodes: torch.Tensor, step, shape: tuple[int, ...],
                 dtype=torch.float64) -> torch.Tensor:
    """``(batch, *S, *shape)`` standard normals (Box-Muller: each pair of :func:`keyed_uniform`
    gives two) at ``step`` (an int, or steps of shape S as in :func:`keyed_bits`), on the CPU:
    the same numbers on every device, in every batch that holds these episodes and whether the
    steps are drawn one by one or together (tests/learning/test_probing.py)."""
    count = math.prod(shape)
    pairs = -(-count // 2)
    u = keyed_uniform(seed, stream, episodes, step, 2 * pairs)
    radius = u[..., :pairs].log_().mul_(-2.0).sqrt_()
    angle = u[..., pairs:].mul_(2.0 * math.pi)
    z = torch.cat([radius * torch.cos(angle), radius * torch.sin(angle)], -1)[..., :count]
    return z.reshape(*u.shape[:-1], *shape).to(dtype)
