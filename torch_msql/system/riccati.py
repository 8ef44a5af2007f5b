"""Model-based ground truth (SPEC section 2-3): the discounted augmented ARE and H*, K*.

Used only to measure the learner, never by it. Shapes, batch first: ``A (batch, n, n)``,
``B (batch, n, m)``, ``C (batch, p, n)``, ``F (batch, q, q)``, ``Cr (batch, p, q)``,
``Q (batch, p, p)``, ``R (batch, m, m)``, ``gamma (batch,)``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import RiccatiError
from .eigen import spectral_radius
from .reconstruction import reconstruction_matrices

__all__ = ["GroundTruth", "augmented_system", "solve_discounted_are", "sda_dare", "dare_check", "ground_truth"]


@dataclass
class GroundTruth:
    """The model-based optimum of a batch of tracking problems (:func:`ground_truth`).

    ``X = [x; w]`` is the augmented state (dimension n + q), ``l = nzp + m`` the length of
    ``z = [zp; u]``.

    Attributes
    ----------
    P : torch.Tensor
        ``(batch, n+q, n+q)``: the stabilizing solution of the discounted augmented ARE.
    Ht : torch.Tensor
        ``(batch, n+q+m, n+q+m)``: the Q-kernel in the augmented state and the input.
    K_X : torch.Tensor
        ``(batch, m, n+q)``: the optimal state feedback ``u = -K_X X``.
    M : torch.Tensor
        ``(batch, n+q, l-m)``: ``[Mu, My, Mr]`` of Lemma 1, ``X = M zp``.
    H : torch.Tensor
        ``(batch, l, l)``: H*, the output-feedback Q-kernel in the SPEC's z order.
    K : torch.Tensor
        ``(batch, m, l-m)``: K*, the optimal output-feedback gain ``u = -K zp``.
    residual : torch.Tensor
        ``(batch,)``: the ARE's relative residual at ``P``.
    """

    P: torch.Tensor
    Ht: torch.Tensor
    K_X: torch.Tensor
    M: torch.Tensor
    H: torch.Tensor
    K: torch.Tensor
    residual: torch.Tensor


def augmented_system(A, B, C, F, Cr, Q):
    """``Tm = blkdiag(A, F)``, ``B1 = [B; 0]``, ``C1 = [C, -Cr]``, ``Pi = C1' Q C1`` (eq. 5-9)."""
    batch, n, m = B.shape
    q = F.shape[-1]
    Tm = torch.zeros(batch, n + q, n + q, dtype=A.dtype, device=A.device)
    Tm[:, :n, :n], Tm[:, n:, n:] = A, F
    B1 = torch.cat([B, torch.zeros(batch, q, m, dtype=B.dtype, device=B.device)], dim=-2)
    C1 = torch.cat([C, -Cr], dim=-1)
    Pi = C1.transpose(-1, -2) @ Q @ C1
    return Tm, B1, C1, Pi


# Doubling steps at most: SDA converges quadratically where a stabilizing solution exists (about
# 10-20 steps here); an episode that has not settled by then is left to scipy.
SDA_STEPS = 80


def sda_dare(A: torch.Tensor, B: torch.Tensor, Q: torch.Tensor, R: torch.Tensor, steps: int = SDA_STEPS):
    """Stabilizing ``X`` of ``X = A'XA - A'XB (R + B'XB)^-1 B'XA + Q`` for a batch at once, by the
    structure-preserving doubling algorithm (Chu, Fan, Lin 2005): with ``A_0 = A``,
    ``G_0 = B R^-1 B'``, ``H_0 = Q`` and ``W = I + G_k H_k``,

        A_k+1 = A_k W^-1 A_k,   G_k+1 = G_k + A_k W^-1 G_k A_k',   H_k+1 = H_k + A_k' H_k W^-1 A_k

    ``H_k`` converges to X. ``A (batch, d, d)``, ``B (batch, d, m)``, ``Q (batch, d, d)``, ``R (batch,
    m, m)``. Returns ``X (batch, d, d)``; where an episode did not settle (no stabilizing
    solution, or too slow) it is whatever the last step left, NaN included: the caller checks."""
    Ak, Hk = A, Q
    Gk = B @ torch.linalg.solve(R, B.transpose(-1, -2))
    eye = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    settled = torch.zeros(A.shape[0], dtype=torch.bool, device=A.device)
    for _ in range(steps):
        W = eye + Gk @ Hk
        WA = torch.linalg.solve(W, Ak)                                # W^-1 A_k
        WG = torch.linalg.solve(W, Gk)                                # W^-1 G_k
        H_next = Hk + Ak.transpose(-1, -2) @ Hk @ WA
        Gk = Gk + Ak @ WG @ Ak.transpose(-1, -2)
        Ak = Ak @ WA
        change = (H_next - Hk).abs().flatten(1).amax(-1)
        settled = settled | (change <= 4 * torch.finfo(A.dtype).eps * H_next.abs().flatten(1).amax(-1))
        Hk = 0.5 * (H_next + H_next.transpose(-1, -2))
        if bool(settled.all()) or not bool(torch.isfinite(Hk).any()):
            break
    return Hk


def dare_check(a, b, pi, r, P):
    """Relative residual ``(batch,)`` of the DARE ``(a, b, pi, r)`` at ``P`` (max|residual| / max|P|) and
    the spectral radius ``(batch,)`` of its closed loop ``a - b (r + b'Pb)^-1 b'P a``."""
    aT, bT = a.transpose(-1, -2), b.transpose(-1, -2)
    G = r + bT @ P @ b
    gain = torch.linalg.solve(G, bT @ P @ a)
    residual = pi + aT @ P @ a - aT @ P @ b @ gain - P
    rel = residual.abs().flatten(1).amax(-1) / P.abs().flatten(1).amax(-1).clamp_min(torch.finfo(P.dtype).tiny)
    radius = spectral_radius(a - b @ gain)
    return rel, radius


def solve_discounted_are(Tm, B1, Pi, R, gamma, *, residual_tol: float = 1e-8):
    """Stabilizing P of ``P = Pi + g Tm'P Tm - g^2 Tm'P B1 (R + g B1'P B1)^-1 B1'P Tm``.

    Solved as the standard DARE of ``(sqrt(g) Tm, sqrt(g) B1, Pi, R)``, all episodes at once by
    :func:`sda_dare`; an episode whose solution fails the checks (relative residual above
    ``residual_tol``, closed loop not stable, not finite) is solved again by scipy. Raises
    :class:`RiccatiError` naming the episode when no stabilizing solution exists or the
    residual is too large. Returns ``P (batch, n+q, n+q)`` and the relative residual ``(batch,)``.
    """
    root = gamma.to(Tm.dtype).sqrt().reshape(-1, 1, 1)
    a, bb = root * Tm.detach(), root * B1.detach()
    pi, r = Pi.detach(), R.detach()
    with torch.no_grad():
        P = sda_dare(a, bb, pi, r)
        P_ok = torch.isfinite(P).flatten(1).all(-1)
        P = torch.where(P_ok.reshape(-1, 1, 1), P, torch.zeros_like(P))
        rel, radius = dare_check(a, bb, pi, r, P)
    ok = P_ok & torch.isfinite(rel) & (rel <= residual_tol) & (radius < 1.0)
    bad = torch.nonzero(~ok).flatten().tolist()
    if bad:
        P_bad, rel_bad = _solve_scipy(Tm, B1, Pi, R, gamma, bad, residual_tol)
        P, rel = P.clone(), rel.clone()
        P[bad], rel[bad] = P_bad, rel_bad
    return P, rel.cpu()


def _solve_scipy(Tm, B1, Pi, R, gamma, episodes: list[int], residual_tol: float):
    """:func:`solve_discounted_are` by scipy, episode by episode, for ``episodes`` (indices)."""
    import scipy.linalg     # only for episodes SDA did not settle: its import is most of start-up
    P_list, res_list = [], []
    for b in episodes:
        g = float(gamma[b])
        a = np.sqrt(g) * Tm[b].detach().cpu().numpy()
        bb = np.sqrt(g) * B1[b].detach().cpu().numpy()
        pi, r = Pi[b].detach().cpu().numpy(), R[b].detach().cpu().numpy()
        # scipy balances the pencil first; with entries of very different sizes (a reference of
        # nearly zero frequency: F = I + 1e-12) balancing itself breaks, so retry without it.
        for balanced in (True, False):
            try:
                with np.errstate(all="ignore"), warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    P = scipy.linalg.solve_discrete_are(a, bb, pi, r, balanced=balanced)
            except (np.linalg.LinAlgError, ValueError) as exc:
                if balanced:
                    continue
                raise RiccatiError(
                    f"cost: the discounted ARE has no stabilizing solution for episode {b} ({exc}); "
                    "check that (A, B) is stabilizable and (A, C) detectable, or change cost.gamma"
                ) from None
            P = 0.5 * (P + P.T)
            G = r + bb.T @ P @ bb
            residual = pi + a.T @ P @ a - a.T @ P @ bb @ np.linalg.solve(G, bb.T @ P @ a) - P
            rel = np.abs(residual).max() / max(np.abs(P).max(), np.finfo(float).tiny)
            closed = a - bb @ np.linalg.solve(G, bb.T @ P @ a)
            radius = np.abs(np.linalg.eigvals(closed)).max()
            if np.isfinite(rel) and rel <= residual_tol and radius < 1.0:
                break
        if not np.isfinite(rel) or rel > residual_tol or radius >= 1.0:
            raise RiccatiError(
                f"cost: no stabilizing solution of the discounted ARE for episode {b} (relative "
                f"residual {rel:.2e}, closed-loop spectral radius of sqrt(gamma)(Tm - B1 K) "
                f"{radius:.6f}); check plant.A/plant.B, cost.Q, cost.R or cost.gamma"
            )
        P_list.append(P)
        res_list.append(rel)
    P = torch.as_tensor(np.stack(P_list), dtype=Tm.dtype, device=Tm.device)
    return P, torch.as_tensor(res_list, dtype=Tm.dtype, device=Tm.device)


def ground_truth(A, B, C, F, Cr, Q, R, gamma, window: int) -> GroundTruth:
    """H*, K* of the output-feedback Q-function in the SPEC's z order (eq. 17, 22).

    Uses the model: only to measure the learner, never by it.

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
    Cr : torch.Tensor
        ``(batch, p, q)``: the reference output map.
    Q : torch.Tensor
        ``(batch, p, p)``: the tracking-error weight.
    R : torch.Tensor
        ``(batch, m, m)``: the input weight.
    gamma : float or torch.Tensor
        Scalar or ``(batch,)``: the discount.
    window : int
        N, the window length.

    Returns
    -------
    GroundTruth
        ``P``, ``Ht``, ``K_X``, ``M``, ``H (batch, l, l)``, ``K (batch, m, nzp)``, ``residual (batch,)``.

    Raises
    ------
    RiccatiError
        An episode's discounted ARE has no stabilizing solution (or its residual is too large).
    """
    gamma = torch.as_tensor(gamma, dtype=A.dtype, device=A.device).reshape(-1).expand(A.shape[0])
    Tm, B1, _, Pi = augmented_system(A, B, C, F, Cr, Q)
    P, residual = solve_discounted_are(Tm, B1, Pi, R, gamma)
    g = gamma.reshape(-1, 1, 1)
    TmT, B1T = Tm.transpose(-1, -2), B1.transpose(-1, -2)
    Ht = torch.cat([
        torch.cat([Pi + g * TmT @ P @ Tm, g * TmT @ P @ B1], dim=-1),
        torch.cat([g * B1T @ P @ Tm, R + g * B1T @ P @ B1], dim=-1),
    ], dim=-2)
    K_X = torch.linalg.solve(R + g * B1T @ P @ B1, g * B1T @ P @ Tm)
    M = torch.cat(reconstruction_matrices(A, B, C, F, window), dim=-1)
    nX = Tm.shape[-1]
    HXX, HXu, HuX, Huu = Ht[:, :nX, :nX], Ht[:, :nX, nX:], Ht[:, nX:, :nX], Ht[:, nX:, nX:]
    MT = M.transpose(-1, -2)
    H = torch.cat([torch.cat([MT @ HXX @ M, MT @ HXu], -1), torch.cat([HuX @ M, Huu], -1)], -2)
    H = 0.5 * (H + H.transpose(-1, -2))
    K = K_X @ M
    return GroundTruth(P=P, Ht=Ht, K_X=K_X, M=M, H=H, K=K, residual=residual)
