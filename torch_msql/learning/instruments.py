"""Instrumental variables for the Bellman least squares on noisy measurements (``learner.estimator: iv``).

With measurement noise ``v`` on y, the rows' ``z[k] = [ubar; ybar; w; u[k]]`` carry ``v[k-1] ...
v[k-N]`` in ybar and, through the feedback ``u[k] = -K zp[k] + p[k]``, in u[k]; the targets carry
``v[k] ...``. Least squares on ``zbar(z)`` is then biased (errors in variables: ``E[Phi'Phi]``
holds the noise's variance) and the bias does not shrink with more rows. Instruments uncorrelated
with all of that noise but correlated with the clean ``z[k]`` make the estimate consistent:

    zeta[k] = [z[k-N]; p[k-N+1]; ...; p[k]]            (l + N m entries, p[j] = u[j] + K zp[j])

``z[k-N]`` holds noise up to ``v[k-N-1]`` only, and the probing ``p`` none: the behaviour's gain K
is known, so p is read off the data exactly. The clean ``z[k]`` is a linear function of ``zeta[k]``
up to the noise's own contribution (Lemma 1 on the lagged window: x[k-N] from it, then N steps of
known inputs), so the quadratic features ``zbar(zeta)`` (and a constant) span what ``zbar(z)``
needs. Every noise term in the residual is either independent of the instruments (zero mean) or
a product of two noise values, whose mean is a constant. A constant residual lands along a
constant combination of the features where there is one (a sinusoid's ``w1^2 + w2^2``: H_ww's
trace, which does not reach K), so on sinusoidal references the gain is consistent. Where the
features hold no constant combination (a decaying reference), that constant biases the estimate
by an amount of the order of the noise variance: an intercept column would absorb it (not done).

Two-stage least squares: with ``U (rows, r)`` an orthonormal basis of the (equilibrated)
instruments, the estimate solves ``U'Phi theta = U'Y`` in least squares, an ``r x f`` system that
goes through :func:`torch_msql.learning.lstsq.solve_bellman_lstsq` as usual (equilibration, rank
decision, invariants: ``Phi E = 0`` implies ``U'Phi E = 0``). On noise-free data ``Phi theta* = Y``
holds exactly, so ``theta*`` solves the projected system too: accuracy is that of its conditioning.

A row needs the N rows before it on the same behaviour trajectory; rows follow each other when
the window of one is the window of the other shifted by a step (checked on the data, exactly:
the values are copies), so the first N rows after each restart have no instruments and drop out.
"""

from __future__ import annotations

import torch

from ..system.plant import batched_matvec
from .features import quadratic_features

__all__ = ["ESTIMATORS", "chained_rows", "applied_probing", "instruments", "instrumental_system", "IV_RANK_RTOL"]

ESTIMATORS = ("lstsq", "iv")
# Instrument directions below this times the largest singular value (equilibrated) are dropped
# as redundant (exactly: a sinusoid's w1^2 + w2^2 beside the constant; otherwise rounding).
IV_RANK_RTOL = 1e-10


def chained_rows(z: torch.Tensor, window: int, ninputs: int, noutputs: int) -> torch.Tensor:
    """``(batch, rows)`` bool: row r directly follows row r-1 on one trajectory, i.e. its window
    is row r-1's window shifted by one step (u[k-1] of row r is row r-1's u[k], and so on).

    ``z (batch, rows, l)`` in the order ``[u(k-1) ... u(k-N), y(k-1) ... y(k-N), w, u(k)]``."""
    N, m, p = window, ninputs, noutputs
    ub, yb, u = z[..., :N * m], z[..., N * m:N * (m + p)], z[..., -m:]
    prev_u, prev_ub, prev_yb = u[:, :-1], ub[:, :-1], yb[:, :-1]
    same = (ub[:, 1:, :m] == prev_u).all(-1)
    if N > 1:
        same &= (ub[:, 1:, m:] == prev_ub[..., :-m]).all(-1) & (yb[:, 1:, p:] == prev_yb[..., :-p]).all(-1)
    first = torch.zeros_like(same[:, :1])
    return torch.cat([first, same], 1)


def applied_probing(z: torch.Tensor, K: torch.Tensor, ninputs: int) -> torch.Tensor:
    """``p[k] = u[k] + K zp[k]`` ``(batch, rows, m)``: the part of each row's action ``u[k]`` that the
    behaviour's gain ``K (batch, m, l - m)`` did not choose, read off ``z (batch, rows, l)``."""
    m = ninputs
    return z[..., -m:] + batched_matvec(K, z[..., :-m])


def instruments(z: torch.Tensor, K: torch.Tensor, window: int, ninputs: int, noutputs: int) -> torch.Tensor:
    """``(batch, rows, r)``: the quadratic features of ``zeta[k]`` and a constant, zero on rows
    without N chained rows before them. ``K (batch, m, l - m)``: the behaviour's gain."""
    N, m = window, ninputs
    probe = applied_probing(z, K, m)                                  # p[k] (batch, rows, m)
    chain = chained_rows(z, window, ninputs, noutputs)
    valid = torch.ones_like(chain)
    for lag in range(N):                                              # rows r-N+1 .. r chained
        valid = valid & torch.cat([torch.zeros_like(chain[:, :lag]), chain[:, :chain.shape[1] - lag]], 1)
    rows = z.shape[1]
    shift = lambda t, lag: torch.cat([torch.zeros_like(t[:, :lag]), t[:, :rows - lag]], 1)  # noqa: E731
    zeta = torch.cat([shift(z, N)] + [shift(probe, lag) for lag in range(N - 1, -1, -1)], -1)
    feats = torch.cat([quadratic_features(zeta), torch.ones_like(zeta[..., :1])], -1)
    return feats * valid.unsqueeze(-1).to(feats.dtype)


def instrumental_system(Phi: torch.Tensor, Y: torch.Tensor, Z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The two-stage system ``(U'Phi (batch, r, f), U'Y (batch, r))`` for ``Phi (batch, rows, f)``,
    ``Y (batch, rows)`` and instruments ``Z (batch, rows, r0)``: ``U`` an orthonormal basis of the
    equilibrated instruments' range (directions below :data:`IV_RANK_RTOL` dropped, zero columns
    in their place). Non-finite data pass through (the solve flags them)."""
    finite = torch.isfinite(Z).flatten(1).all(-1).reshape(-1, 1, 1)
    Z = torch.where(finite, Z, torch.zeros_like(Z))
    scale = Z.abs().amax(1, keepdim=True)
    Zs = Z / torch.where(scale > 0, scale, torch.ones_like(scale))
    U, s, _ = torch.linalg.svd(Zs, full_matrices=False)
    keep = s > IV_RANK_RTOL * s[..., :1]
    U = U * keep.unsqueeze(1).to(U.dtype)
    Ut = U.transpose(-1, -2)
    return Ut @ Phi, (Ut @ Y.unsqueeze(-1))[..., 0]
