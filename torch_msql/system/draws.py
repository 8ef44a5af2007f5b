"""Counter-based random draws keyed per episode: the numbers of episode i depend only on
(seed, stream, i, step), never on the batch size or on how the episodes are sharded.

Each draw hashes its key with the splitmix64 finalizer (int64 arithmetic, wrapping like uint64:
the bits match the reference implementation on Python integers, tests/run/test_sharded.py), takes
the top 53 bits as a uniform in (0, 1] and turns each pair of uniforms into two N(0, 1) by
Box-Muller. The work is O(batch x draws per episode), elementwise, with no state to
carry: a checkpoint only needs the step counters of the caller.
"""

from __future__ import annotations

import math

import torch

__all__ = ["STREAMS", "keyed_bits", "keyed_uniform", "keyed_normal"]

# One stream per consumer, so that the probing, the noise and the evaluation windows never
# share numbers even under the same seed.
STREAMS = {"probing": 1, "measurement": 2, "process": 3, "windows": 4}

_MASK64 = (1 << 64) - 1


def _signed(c: int) -> int:
    """A uint64 constant as the int64 with the same bits."""
    return c - (1 << 64) if c >= 1 << 63 else c


_GOLDEN, _M1, _M2 = _signed(0x9E3779B97F4A7C15), _signed(0xBF58476D1CE4E5B9), _signed(0x94D049BB133111EB)


def _shr(z: torch.Tensor, s: int) -> torch.Tensor:
    """Logical right shift of int64 bits (torch shifts signed values arithmetically)."""
    return (z >> s) & ((1 << (64 - s)) - 1)


def _mix(z: torch.Tensor) -> torch.Tensor:
    """splitmix64: add the golden gamma, then its finalizer (a bijection of 64-bit words)."""
    z = z + _GOLDEN
    z = (z ^ _shr(z, 30)) * _M1
    z = (z ^ _shr(z, 27)) * _M2
    return z ^ _shr(z, 31)


def keyed_bits(seed: int, stream: int, episodes: torch.Tensor, step, count: int) -> torch.Tensor:
    """``(batch, *S, count)`` int64 words for ``episodes (batch,)`` (global indices) at ``step``
    (an int, S = (); or an int64 tensor of steps of shape S): word j of episode i at step k is a
    hash of (seed, stream, i, k, j) alone, whichever steps are drawn together."""
    steps = torch.as_tensor(step, dtype=torch.int64)
    head = _mix(_mix(torch.tensor([_signed(seed & _MASK64)], dtype=torch.int64)) + stream)
    base = _mix(head + episodes.to(torch.int64).cpu()).reshape(-1, *([1] * steps.dim()))
    key = _mix(base + steps)                                                        # (batch, *S)
    return _mix(key.unsqueeze(-1) + torch.arange(count, dtype=torch.int64))


def keyed_uniform(seed: int, stream: int, episodes: torch.Tensor, step, count: int,
                  dtype=torch.float64) -> torch.Tensor:
    """``(batch, *S, count)`` uniforms in (0, 1]: the top 53 bits of :func:`keyed_bits`, plus one."""
    top = _shr(keyed_bits(seed, stream, episodes, step, count), 11) + 1
    return top.to(torch.float64).mul_(2.0 ** -53).to(dtype)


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
