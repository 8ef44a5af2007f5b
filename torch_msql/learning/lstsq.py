"""Batched Bellman least squares ``Phi theta = Y``, one independent system per episode.

The feature columns are equilibrated (divided by their largest magnitude) and the targets
scaled before solving, so that signals of very different sizes (a 311 V reference beside
millivolt probing) do not ruin the conditioning; the solution is unscaled afterwards.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["LstsqResult", "solve_bellman_lstsq"]


class LstsqResult(NamedTuple):
    """``theta (batch, f)``; ``rank (batch,)``, ``cond (batch,)`` of the scaled ``Phi``;
    ``finite (batch,)``: False where the episode's data held NaN or Inf (its theta is zero)."""

    theta: torch.Tensor
    rank: torch.Tensor
    cond: torch.Tensor
    finite: torch.Tensor


def solve_bellman_lstsq(Phi: torch.Tensor, Y: torch.Tensor, *, rank_rtol: float = 1e-10,
                        rcond: float | None = None) -> LstsqResult:
    """Solve every episode's system in one ``torch.linalg.lstsq`` call.

    Args:
        Phi: ``(batch, rows, f)`` features; row r of episode b uses only episode b's data.
        Y: ``(batch, rows)`` targets.
        rank_rtol: singular values below ``rank_rtol * s_max`` count as lost rank in the report.
        rcond: cut-off of the minimum-norm solve of rank-deficient episodes (CPU driver
            ``gelsd``); None: LAPACK's default.
    """
    finite = torch.isfinite(Phi).all(-1).all(-1) & torch.isfinite(Y).all(-1)
    keep = finite.reshape(-1, 1, 1)
    Phi = torch.where(keep, Phi, torch.zeros_like(Phi))
    Y = torch.where(keep[..., 0], Y, torch.zeros_like(Y))
    tiny = torch.finfo(Phi.dtype).tiny
    col_scale = Phi.abs().amax(dim=1).clamp_min(tiny)                      # (batch, f)
    y_scale = Y.abs().amax(dim=1, keepdim=True).clamp_min(tiny)           # (batch, 1)
    Phi_s = Phi / col_scale.unsqueeze(1)
    Y_s = Y / y_scale
    s = torch.linalg.svdvals(Phi_s)
    s_max = s[..., :1].clamp_min(tiny)
    rank = (s > rank_rtol * s_max).sum(-1)
    # Full-rank episodes: QR (gels), as fast as gelsy here. Rank-deficient ones: gelsd (SVD,
    # minimum norm). Not gelsy: torch leaves its pivot array uninitialized, so its results
    # (even its rank) depend on stale memory and differ from call to call (pytorch#187411).
    # CUDA offers only gels.
    full = (rank == Phi.shape[2]) & (Phi.shape[1] >= Phi.shape[2])
    sol = torch.zeros_like(Phi_s[..., 0, :])
    if Phi.device.type != "cpu":
        sol = torch.linalg.lstsq(Phi_s, Y_s.unsqueeze(-1), rcond=rcond, driver="gels").solution[..., 0]
    else:
        for subset, driver in ((full, "gels"), (~full, "gelsd")):
            if bool(subset.any()):
                idx = torch.nonzero(subset).flatten()
                sol[idx] = torch.linalg.lstsq(Phi_s[idx], Y_s[idx].unsqueeze(-1), rcond=rcond,
                                              driver=driver).solution[..., 0]
    theta = sol * y_scale / col_scale
    cond = s_max[..., 0] / s[..., -1].clamp_min(tiny)
    if Phi.shape[1] < Phi.shape[2]:        # fewer rows than unknowns: rank deficient by design
        cond = torch.full_like(cond, float("inf"))
    theta = torch.where(finite.unsqueeze(-1), theta, torch.zeros_like(theta))
    return LstsqResult(theta, rank, cond, finite)
