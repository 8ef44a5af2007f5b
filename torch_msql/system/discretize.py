"""Zero-order-hold discretization of a batch of continuous-time linear systems."""

from __future__ import annotations

import torch

__all__ = ["zero_order_hold"]


def zero_order_hold(Ac: torch.Tensor, Bc: torch.Tensor, T: torch.Tensor | float):
    """Exact discretization of ``dx/dt = Ac x + Bc u`` with the input held over each period.

    ``A = expm(Ac T)`` and ``B = int_0^T expm(Ac s) ds Bc`` from one exponential of the block
    matrix ``[[Ac, Bc], [0, 0]] T`` (Van Loan), so no inverse of Ac is needed.

    Parameters
    ----------
    Ac : torch.Tensor
        ``(batch, n, n)``: the continuous state matrices.
    Bc : torch.Tensor
        ``(batch, n, m)``: the continuous input matrices.
    T : torch.Tensor or float
        Scalar or ``(batch,)``: the sampling period in seconds.

    Returns
    -------
    A : torch.Tensor
        ``(batch, n, n)``, ``expm(Ac T)``.
    B : torch.Tensor
        ``(batch, n, m)``, ``int_0^T expm(Ac s) ds Bc``.
    """
    batch, n, m = Bc.shape
    T = torch.as_tensor(T, dtype=Ac.dtype, device=Ac.device).reshape(-1, 1, 1)
    block = torch.zeros(batch, n + m, n + m, dtype=Ac.dtype, device=Ac.device)
    block[:, :n, :n] = Ac
    block[:, :n, n:] = Bc
    E = torch.linalg.matrix_exp(block * T)
    return E[:, :n, :n], E[:, :n, n:]
