"""Quadratic features of the Q-function ``Q(z) = z' H z`` and the gain it implies (eq. 29-33).

``zbar = [z1^2, z1 z2, ..., z1 zl, z2^2, ..., zl^2]`` (upper triangle, row by row); the unknown
vector ``theta`` holds ``H_ii`` on the diagonal and ``2 H_ik`` off it.
"""

from __future__ import annotations

import torch

from ..errors import ConfigError

__all__ = ["num_features", "check_samples", "quadratic_features", "theta_to_kernel", "kernel_to_theta",
           "quadratic_form", "greedy_gain"]


def num_features(l: int) -> int:
    return l * (l + 1) // 2


# The paper's rows per iteration (L = 30), the default wherever they determine the unknowns.
PAPER_ROWS = 30


def default_samples(l: int) -> int:
    """Rows per iteration when ``samples`` is None: the paper's 30 where they determine the
    l(l+1)/2 unknowns of H, else the unknowns plus 10."""
    f = num_features(l)
    return PAPER_ROWS if f <= PAPER_ROWS else f + 10


def check_samples(samples: int, l: int) -> None:
    """The least squares of eq. 31-33 need at least one row per unknown of H: else a
    :class:`ConfigError` naming ``learner.samples`` (``LearnerSettings.samples``)."""
    nf = num_features(l)
    if samples < nf:
        raise ConfigError(f"learner.samples: {samples} rows cannot determine the {nf} unknowns of H "
                          f"(l = {l}); set learner.samples (LearnerSettings.samples) >= {nf}")


def quadratic_features(z: torch.Tensor) -> torch.Tensor:
    """``z (..., l)`` -> ``zbar (..., l(l+1)/2)``."""
    l = z.shape[-1]
    if z.requires_grad:                 # out= products do not record a graph
        i, k = torch.triu_indices(l, l, device=z.device)
        return z[..., i] * z[..., k]
    out = torch.empty(*z.shape[:-1], num_features(l), dtype=z.dtype, device=z.device)
    # row i of the upper triangle, z_i [z_i ... z_l], as one product into its slice of the output:
    # l contiguous products, a third of the time of two gathers and a product of their copies
    start = 0
    for i in range(l):
        torch.mul(z[..., i:i + 1], z[..., i:], out=out[..., start:start + l - i])
        start += l - i
    return out


def theta_to_kernel(theta: torch.Tensor, l: int) -> torch.Tensor:
    """``theta (..., l(l+1)/2)`` -> symmetric ``H (..., l, l)``."""
    i, k = torch.triu_indices(l, l, device=theta.device)
    upper = torch.zeros(*theta.shape[:-1], l, l, dtype=theta.dtype, device=theta.device)
    upper[..., i, k] = theta
    # Off the diagonal theta holds 2 H_ik; on it, H_ii (counted twice by the sum).
    return 0.5 * (upper + upper.transpose(-1, -2))


def kernel_to_theta(H: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`theta_to_kernel` for symmetric ``H (..., l, l)``."""
    l = H.shape[-1]
    i, k = torch.triu_indices(l, l, device=H.device)
    return torch.where(i == k, 1.0, 2.0).to(H.dtype) * H[..., i, k]


def quadratic_form(H: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """``z' H z`` for ``H (batch, l, l)`` and ``z (batch, *S, l)`` -> ``(batch, *S)``."""
    batch, *extra, l = z.shape
    flat = z.reshape(batch, -1, l)
    return torch.einsum("bsi,bij,bsj->bs", flat, H, flat).reshape(batch, *extra)


def greedy_gain(H: torch.Tensor, ninputs: int) -> torch.Tensor:
    """``K = Huu^-1 H_u,zp`` (eq. 29) for ``H (batch, l, l)`` -> ``K (batch, m, l - m)``.

    Episodes whose ``Huu`` is singular get NaN rows (flagged downstream), not an exception that
    would stop the whole batch.
    """
    m = ninputs
    K, info = torch.linalg.solve_ex(H[..., -m:, -m:], H[..., -m:, :-m])
    return torch.where((info == 0).reshape(-1, *([1] * (K.dim() - 1))), K,
                       torch.full_like(K, float("nan")))
