"""Windowed state reconstruction (Lemma 1 of the paper, SPEC section 3).

The learner never sees x. It sees the window ``zp[k] = [ubar; ybar; w[k-N]]`` with
``ubar = [u[k-1]; ...; u[k-N]]`` and ``ybar = [y[k-1]; ...; y[k-N]]`` (newest first), and the
augmented state is ``X[k] = [x[k]; w[k]] = M zp[k]`` with ``M = [Mu, My, Mr]`` when (A, C) is
observable and N is at least its observability index.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

__all__ = ["Window", "WindowedReconstruction", "reconstruction_matrices", "observability_index", "default_window"]


class Window(NamedTuple):
    """The last N samples, newest first.

    Attributes
    ----------
    ubar : torch.Tensor
        ``(batch, *S, N, m)``: ``u[k-1], ..., u[k-N]``.
    ybar : torch.Tensor
        ``(batch, *S, N, p)``: ``y[k-1], ..., y[k-N]``.
    wbar : torch.Tensor
        ``(batch, *S, N, q)``: the reference states (``wbar[..., -1, :]`` is w[k-N]).
    """

    ubar: torch.Tensor
    ybar: torch.Tensor
    wbar: torch.Tensor


class WindowedReconstruction(nn.Module):
    """Keeps the last N inputs, outputs and reference states and emits ``zp`` in SPEC order.

    Stateless: the window is a :class:`Window` value passed in and returned, so the same module
    serves one trajectory, a batch of rollouts and autograd through time alike.

    Parameters
    ----------
    window : int
        N, the number of past samples kept.
    ninputs : int
        m, the plant's input dimension.
    noutputs : int
        p, the plant's output dimension.
    nexo : int
        q, the exosystem's state dimension.
    """

    def __init__(self, window: int, ninputs: int, noutputs: int, nexo: int):
        super().__init__()
        self.window, self.ninputs, self.noutputs, self.nexo = window, ninputs, noutputs, nexo

    @property
    def nzp(self) -> int:
        """Length of zp: mN + pN + q."""
        return (self.ninputs + self.noutputs) * self.window + self.nexo

    def empty(self, *shape: int, dtype=torch.float64, device=None) -> Window:
        """An all-zero window for leading dimensions ``shape``.

        Parameters
        ----------
        *shape : int
            The leading dimensions, for example ``(batch,)`` or ``(batch, S)``.
        dtype : torch.dtype
            Of the window (default float64).
        device : torch.device or str, optional
            Of the window (default the CPU).

        Returns
        -------
        Window
            ``ubar (*shape, N, m)``, ``ybar (*shape, N, p)``, ``wbar (*shape, N, q)``, zeros.
        """
        N = self.window
        return Window(
            torch.zeros(*shape, N, self.ninputs, dtype=dtype, device=device),
            torch.zeros(*shape, N, self.noutputs, dtype=dtype, device=device),
            torch.zeros(*shape, N, self.nexo, dtype=dtype, device=device),
        )

    @staticmethod
    def push(window: Window, u: torch.Tensor, y: torch.Tensor, w: torch.Tensor) -> Window:
        """Shift in the samples of step k; the oldest ones drop out.

        Parameters
        ----------
        window : Window
            ``ubar (..., N, m)``, ``ybar (..., N, p)``, ``wbar (..., N, q)``.
        u : torch.Tensor
            ``(..., m)``: the input of step k.
        y : torch.Tensor
            ``(..., p)``: the output of step k.
        w : torch.Tensor
            ``(..., q)``: the reference state of step k.

        Returns
        -------
        Window
            The same shapes, the new samples first.
        """
        return Window(*(torch.cat([new.unsqueeze(-2), old[..., :-1, :]], dim=-2)
                        for new, old in zip((u, y, w), window)))

    @staticmethod
    def forward(window: Window) -> torch.Tensor:
        """``zp = [ubar; ybar; w[k-N]]`` from a window.

        Parameters
        ----------
        window : Window
            ``ubar (..., N, m)``, ``ybar (..., N, p)``, ``wbar (..., N, q)``.

        Returns
        -------
        torch.Tensor
            ``zp (..., mN + pN + q)``.
        """
        return torch.cat([window.ubar.flatten(-2), window.ybar.flatten(-2), window.wbar[..., -1, :]], -1)


def _powers(A: torch.Tensor, count: int) -> list[torch.Tensor]:
    """``[I, A, A^2, ..., A^(count-1)]`` for ``A (batch, n, n)``."""
    out = [torch.eye(A.shape[-1], dtype=A.dtype, device=A.device).expand_as(A)]
    for _ in range(count - 1):
        out.append(out[-1] @ A)
    return out


def observability_index(A: torch.Tensor, C: torch.Tensor, rtol: float = 1e-10) -> torch.Tensor:
    """Smallest N with rank [C; CA; ...; CA^(N-1)] = n, per episode; 0 where (A, C) is unobservable.

    Rank is judged on the row-normalized stacked matrix relative to its largest singular value.

    Parameters
    ----------
    A : torch.Tensor
        ``(batch, n, n)``.
    C : torch.Tensor
        ``(batch, p, n)``.
    rtol : float
        Singular values above ``rtol`` times the largest count towards the rank.

    Returns
    -------
    torch.Tensor
        ``(batch,)`` integer (int64) tensor.
    """
    batch, n, _ = A.shape
    index = torch.zeros(batch, dtype=torch.long)
    blocks, CAk = [], C
    for k in range(1, n + 1):
        blocks.append(CAk)
        O = torch.cat(blocks, dim=-2)
        O = O / O.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(O.dtype).tiny)
        s = torch.linalg.svdvals(O)
        rank = (s > rtol * s[..., :1]).sum(-1).cpu()
        index = torch.where((index == 0) & (rank == n), torch.full_like(index, k), index)
        CAk = CAk @ A
    return index


def default_window(A: torch.Tensor, C: torch.Tensor) -> int:
    """The window a problem takes when none is given: the largest observability index of the
    episodes' ``(A, C)``, at least 2 (an unobservable pair is refused by the assumptions' check)."""
    return max(2, int(observability_index(A, C).max()))


def reconstruction_matrices(A, B, C, F, window: int):
    """``Mu (batch, n+q, mN)``, ``My (batch, n+q, pN)``, ``Mr (batch, n+q, q)`` of Lemma 1.

    ``X[k] = Mu ubar + My ybar + Mr w[k-N]``; exact when N is at least the observability index.
    Uses the model: ground-truth side only.

    Parameters
    ----------
    A : torch.Tensor
        ``(batch, n, n)``.
    B : torch.Tensor
        ``(batch, n, m)``.
    C : torch.Tensor
        ``(batch, p, n)``.
    F : torch.Tensor
        ``(batch, q, q)``: the exosystem's state transition.
    window : int
        N, the window length.

    Returns
    -------
    Mu : torch.Tensor
        ``(batch, n+q, mN)``.
    My : torch.Tensor
        ``(batch, n+q, pN)``.
    Mr : torch.Tensor
        ``(batch, n+q, q)``.
    """
    batch, n, m = B.shape
    p, q, N = C.shape[-2], F.shape[-1], window
    Ap = _powers(A, N + 1)
    W = torch.cat([C @ Ap[N - 1 - i] for i in range(N)], dim=-2)           # (batch, pN, n)
    U = torch.cat([Ap[j] @ B for j in range(N)], dim=-1)                   # (batch, n, mN)
    D = torch.zeros(batch, p * N, m * N, dtype=A.dtype, device=A.device)
    for i in range(N):              # row block i: y[k-1-i]; column block j: u[k-1-j]
        for j in range(i + 1, N):
            D[:, i * p:(i + 1) * p, j * m:(j + 1) * m] = C @ Ap[j - i - 1] @ B
    AN_Wpinv = Ap[N] @ torch.linalg.pinv(W)
    zeros = lambda r, c: torch.zeros(batch, r, c, dtype=A.dtype, device=A.device)  # noqa: E731
    Mu = torch.cat([U - AN_Wpinv @ D, zeros(q, m * N)], dim=-2)
    My = torch.cat([AN_Wpinv, zeros(q, p * N)], dim=-2)
    Mr = torch.cat([zeros(n, q), torch.linalg.matrix_power(F, N)], dim=-2)
    return Mu, My, Mr
