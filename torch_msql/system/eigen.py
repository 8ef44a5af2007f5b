"""Eigenvalues of batches of small matrices that do not abort a run.

LAPACK's nonsymmetric QR algorithm (geev) can fail to converge on a matrix with a nilpotent
block: MKL's, which torch's CPU build uses, fails on the loop map of a window register under a
zero gain (a shift register, four eigenvalues at 0: benchmarks/bench_scaling.py, order 4, m = p
= 2, 4,096 episodes), where the reference LAPACK of NumPy converges. ``torch.linalg.eigvals``
then raises for the whole batch. Here the batch goes to torch first, then, only if that fails,
matrix by matrix to torch and, for a matrix it cannot resolve, to NumPy, with NaN for a matrix
no routine resolves.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["eigvals", "spectral_radius"]


def eigvals(M: torch.Tensor) -> torch.Tensor:
    """``(batch, n, n)`` -> complex ``(batch, n)`` on ``M``'s device: ``torch.linalg.eigvals``; where
    it fails on the batch, matrix by matrix (torch's numbers for those it resolves, so an episode's
    do not depend on the rest of its batch), NumPy's for a matrix torch cannot resolve, and NaN
    for one neither resolves (or one that holds NaN/Inf)."""
    try:
        return torch.linalg.eigvals(M)
    except torch.linalg.LinAlgError:
        pass
    flat = M.reshape(-1, *M.shape[-2:])
    out = []
    for A in flat:
        try:
            out.append(torch.linalg.eigvals(A))
            continue
        except torch.linalg.LinAlgError:
            pass
        a = A.detach().cpu().numpy()
        try:
            values = np.linalg.eigvals(a)
        except np.linalg.LinAlgError:
            values = np.full(a.shape[-1], np.nan)
        out.append(torch.from_numpy(values).to(device=M.device, dtype=torch.complex64 if M.dtype == torch.float32
                                               else torch.complex128))
    return torch.stack(out).reshape(*M.shape[:-1])


def spectral_radius(M: torch.Tensor) -> torch.Tensor:
    """``(batch, n, n)`` -> ``(batch,)``: max |eigenvalue| (NaN where none is found)."""
    return eigvals(M).abs().amax(-1)
