"""Eigenvalues of batches of small matrices that do not abort a run.

LAPACK's nonsymmetric QR algorithm (geev) can fail to converge on a matrix with a nilpotent
block: MKL's, which torch's CPU build uses, fails on the loop map of a window register under a
zero gain (a shift register, four eigenvalues at 0: benchmarks/bench_scaling.py, order 4, m = p
= 2, 4,096 episodes), where the reference LAPACK of NumPy converges. ``torch.linalg.eigvals``
then raises for the whole batch. Here the batch goes to torch first, then, only if that fails,
to NumPy, then matrix by matrix, with NaN for a matrix no routine resolves.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["eigvals", "spectral_radius"]


def eigvals(M: torch.Tensor) -> torch.Tensor:
    """``(batch, n, n)`` -> complex ``(batch, n)`` on ``M``'s device: ``torch.linalg.eigvals``,
    where it fails NumPy's, and NaN for a matrix neither resolves (or one that holds NaN/Inf)."""
    try:
        return torch.linalg.eigvals(M)
    except torch.linalg.LinAlgError:
        pass
    A = M.detach().cpu().numpy()
    ctype = np.complex64 if A.dtype == np.float32 else np.complex128
    try:
        values = np.linalg.eigvals(A).astype(ctype)
    except np.linalg.LinAlgError:
        values = np.full(A.shape[:-1], np.nan, dtype=ctype)
        for idx in np.ndindex(*A.shape[:-2]):
            try:
                values[idx] = np.linalg.eigvals(A[idx])
            except np.linalg.LinAlgError:
                pass
    return torch.from_numpy(values).to(M.device)


def spectral_radius(M: torch.Tensor) -> torch.Tensor:
    """``(batch, n, n)`` -> ``(batch,)``: max |eigenvalue| (NaN where none is found)."""
    return eigvals(M).abs().amax(-1)
