"""What the data cannot determine: the null directions of the Bellman least squares.

A direction ``v`` in feature space with ``Phi v = 0`` is a quadratic relation among the entries
of z that holds on every row of the data (for a reference of two harmonics, q = 4, the relation
``(w1^2 + w2^2) / c1 - (w3^2 + w4^2) / c2 = 0``). Along such a direction H is not determined:
all of ``theta + a v`` fit the data equally well. This module finds those directions, removes
them from the solution (the minimum-norm least-squares solution in the unscaled coordinates of
``theta``, the same from one iteration to the next, so that ``max|H^(j+1) - H^j|`` measures
only what the data determine) and says whether they reach K: K = Huu^-1 H_u,zp uses only the
features that contain u[k], so directions without them leave K determined.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["NullSpace", "null_space", "minimum_norm", "project_out", "z_labels", "describe_direction",
           "gain_features"]

# A null direction whose part on the u[k] features (unit vector in the equilibrated coordinates
# that the solver sees) is above this reaches K. Structural directions measured here sit at
# 1e-14..1e-12; directions of genuinely missing excitation (no probing) are of order one.
GAIN_TOL = 1e-6


class NullSpace(NamedTuple):
    """``basis (batch, f, f)``: unit null directions in unscaled theta coordinates, zero columns
    where the direction is determined; ``count (batch,)`` of undetermined directions;
    ``gain_determined (batch,)``: no null direction reaches K; ``cond (batch,)``: condition number
    of the determined part of the equilibrated features (s_max over the smallest kept value)."""

    basis: torch.Tensor
    count: torch.Tensor
    gain_determined: torch.Tensor
    cond: torch.Tensor


def gain_features(l: int, ninputs: int, device=None) -> torch.Tensor:
    """``(f,)`` bool: the features ``z_i z_k`` that contain u[k] (the last ``ninputs`` of z)."""
    _, k = torch.triu_indices(l, l, device=device)
    return k >= l - ninputs


def null_space(Phi: torch.Tensor, rank: torch.Tensor, ninputs: int,
               rank_rtol: float = 1e-10) -> NullSpace:
    """Null directions of ``Phi (batch, rows, f)`` beyond ``rank (batch,)`` (as the solver
    counted it: singular values above ``rank_rtol s_max`` of the column-equilibrated matrix)."""
    batch, rows, f = Phi.shape
    tiny = torch.finfo(Phi.dtype).tiny
    Phi = torch.where(torch.isfinite(Phi), Phi, torch.zeros_like(Phi))
    col_scale = Phi.abs().amax(dim=1)                                       # (batch, f)
    col_scale = torch.where(col_scale > 0, col_scale, torch.ones_like(col_scale))   # zero columns
    _, s, Vh = torch.linalg.svd(Phi / col_scale.unsqueeze(1), full_matrices=True)
    V = Vh.transpose(-1, -2)                                                # (batch, f, f)
    rank = rank.to(Phi.device).reshape(-1, 1)
    undetermined = torch.arange(f, device=Phi.device).unsqueeze(0) >= rank  # (batch, f)
    l = int(round((-1 + (1 + 8 * f) ** 0.5) / 2))
    on_gain = gain_features(l, ninputs, Phi.device)
    reach = (V[:, on_gain, :].norm(dim=1) > GAIN_TOL) & undetermined         # (batch, f)
    basis = V / col_scale.unsqueeze(-1)                                     # Phi (V / cs) = 0
    basis = basis / basis.norm(dim=1, keepdim=True).clamp_min(tiny)
    basis = basis * undetermined.unsqueeze(1)
    kept = torch.gather(s, -1, (rank - 1).clamp(0, s.shape[-1] - 1))[:, 0]
    cond = s[:, 0] / kept.clamp_min(tiny)
    return NullSpace(basis, undetermined.sum(-1), ~reach.any(-1), cond)


def project_out(theta: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """``theta (batch, f)`` without its component in the span of ``basis (batch, f, f)``."""
    coef = torch.linalg.pinv(basis) @ theta.unsqueeze(-1)
    return theta - (basis @ coef)[..., 0]


def z_labels(ninputs: int, noutputs: int, nexo: int, window: int) -> list[str]:
    """Names of the entries of ``z = [ubar; ybar; w[k-N]; u[k]]`` in SPEC order."""
    def name(sym, c, count):
        return sym if count == 1 else f"{sym}{c + 1}"
    labels = [f"{name('u', c, ninputs)}(k-{i + 1})" for i in range(window) for c in range(ninputs)]
    labels += [f"{name('y', c, noutputs)}(k-{i + 1})" for i in range(window) for c in range(noutputs)]
    labels += [f"w{c + 1}(k-{window})" for c in range(nexo)]
    labels += [f"{name('u', c, ninputs)}(k)" for c in range(ninputs)]
    return labels


def describe_direction(v: torch.Tensor, labels: list[str], max_terms: int = 6) -> str:
    """A null direction ``v (f,)`` as the quadratic relation it expresses, largest terms first,
    coefficients scaled so that the largest is 1: ``w1^2 + w2^2 - 0.25 w3^2 ... = 0``."""
    l = len(labels)
    i, k = torch.triu_indices(l, l)
    v = v.detach().cpu().double()
    peak = v.abs().max()
    if peak == 0:
        return "0"
    v = v / peak * (1.0 if float(v[v.abs().argmax()]) > 0 else -1.0)
    mags = [round(abs(float(c)), 4) for c in v]            # ties (equal coefficients) by index
    order = sorted((j for j in range(len(mags)) if mags[j] > 1e-3), key=lambda j: (-mags[j], j))
    order = order[:max_terms]
    terms = []
    for n, j in enumerate(order):
        a, b = labels[int(i[j])], labels[int(k[j])]
        mono = f"{a}^2" if a == b else f"{a} {b}"
        c = float(v[j])
        sign = "-" if c < 0 else ("" if n == 0 else "+")
        mag = "" if abs(abs(c) - 1) < 5e-4 else f"{abs(c):.3g} "
        terms.append(f"{sign} {mag}{mono}".strip() if n else f"{sign}{mag}{mono}")
    more = " + ..." if int((v.abs() > 1e-3).sum()) > len(order) else ""
    return " ".join(terms) + more + " = 0"


def minimum_norm(Phi: torch.Tensor, res, ninputs: int, rank_rtol: float = 1e-10):
    """``res`` (an :class:`~torch_msql.lstsq.LstsqResult` for ``Phi (batch, rows, f)``) with the
    undetermined directions of each rank-deficient episode removed from ``theta``, and the
    :class:`NullSpace` (None when every episode has full rank: then nothing is computed)."""
    f = Phi.shape[-1]
    deficient = res.finite & (res.rank.to(Phi.device) < f)
    if not bool(deficient.any()):
        return res, None
    rank = torch.where(deficient, res.rank.to(Phi.device), torch.full_like(res.rank, f).to(Phi.device))
    null = null_space(Phi, rank, ninputs, rank_rtol)
    # A feature that is zero on all rows says nothing: its coefficient is 0 in the minimum-norm
    # solution (the solver's rounding there, unscaled by a zero column, would be astronomic).
    zero = torch.where(torch.isfinite(Phi), Phi, torch.zeros_like(Phi)).abs().amax(dim=1) == 0
    theta = torch.where(zero, torch.zeros_like(res.theta), res.theta)
    theta = torch.where(deficient.unsqueeze(-1), project_out(theta, null.basis), res.theta)
    return res._replace(theta=theta), null
