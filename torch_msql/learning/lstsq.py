"""Batched Bellman least squares ``Phi theta = Y``, one independent system per episode.

The feature columns are equilibrated (divided by their largest magnitude) and the targets
scaled before solving, so that signals of very different sizes (a 311 V reference beside
millivolt probing) do not ruin the conditioning; the solution is unscaled afterwards.

Lost rank is decided from precision: a singular value of the equilibrated system counts as lost
when it is below what rounding in the working dtype can leave there, ``eps max(rows, f) s_max``
(:func:`rank_cutoff`, the cut-off of numpy's ``matrix_rank`` and of LAPACK's drivers), not at a
fixed fraction of s_max; ``rank_rtol`` overrides it. Exact invariants (known null directions,
:mod:`.identifiability`) enter as constraints ``E' theta = 0``: appended as rows, they make the
system full rank, and since ``Phi E = 0`` the solution is the minimum-norm one along E, from the
same QR solve as every other episode. Only episodes that lose rank beyond the invariants take
the SVD path.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .identifiability import NullSpace, lost_directions, project_out

__all__ = ["LstsqResult", "CondBracket", "solve_bellman_lstsq", "weakest_of", "rank_cutoff",
           "equilibrated_constraints", "exact_cond", "with_exact_cond", "WEAK_RTOL", "MAX_WEAK"]

# Kept directions whose singular value is below WEAK_RTOL s_max are reported as weak (real but
# poorly excited); the MAX_WEAK weakest of them per episode are returned.
WEAK_RTOL = 1e-8
MAX_WEAK = 3
# A bound on cond settles a rank decision only this far inside the cut-off: the singular values
# an SVD computes are off by about eps s_max, the cut-off's own size, so 4 leaves no doubt.
RANK_MARGIN = 4.0
# ... and a weak-direction decision this far inside WEAK_RTOL: there the computed values are
# off by eps cond relative (1e-8 at cond 1e8), far below 1 %.
WEAK_MARGIN = 1.01


class CondBracket(NamedTuple):
    """Where a solve bounded the condition from a QR instead of computing singular values
    (``estimate_cond``): ``lo (batch,)``, ``hi (batch,)`` certified bounds on the 2-norm cond
    (equal to it where ``exact (batch,)``), and the equilibrated systems ``A (k, rows, f)`` the
    solve saw, row ``rows[b]`` for episode b (``rows (batch,)``, -1 where exact), from which
    :func:`exact_cond` finds cond where a decision needs it: the same singular values, so the
    same numbers, as a solve that computed them all."""

    lo: torch.Tensor
    hi: torch.Tensor
    exact: torch.Tensor
    A: torch.Tensor
    rows: torch.Tensor


class LstsqResult(NamedTuple):
    """``theta (batch, f)``; ``rank (batch,)``: the rank the data determine (features less exact
    invariants less lost rank), ``cond (batch,)`` of the determined part of the scaled system;
    ``finite (batch,)``: False where the episode's data held NaN or Inf (its theta is zero);
    ``null``: the lost rank beyond the invariants (:class:`NullSpace`, None when there is none);
    ``weak (batch, f, MAX_WEAK)`` unit unscaled directions and ``weak_size (batch, MAX_WEAK)``
    their relative singular values s / s_max (NaN where there is none; None if not asked);
    ``scaled (batch, f)``: the solution in the equilibrated coordinates the solver saw (its
    error is bounded by about eps cond max|scaled|, which sets what a feature's coefficient
    can resolve)."""

    theta: torch.Tensor
    rank: torch.Tensor
    cond: torch.Tensor
    finite: torch.Tensor
    null: NullSpace | None = None
    weak: torch.Tensor | None = None
    weak_size: torch.Tensor | None = None
    scaled: torch.Tensor | None = None
    bracket: CondBracket | None = None


def exact_cond(bracket: CondBracket, idx: torch.Tensor) -> torch.Tensor:
    """``(len(idx),)``: the 2-norm cond of the episodes ``idx`` of a solve that bracketed it, from
    the singular values of their systems (full rank: certified by the bracket), as the solve
    computes cond for every episode without ``estimate_cond``."""
    s = torch.linalg.svdvals(bracket.A[bracket.rows[idx]])
    return s[:, 0] / s[:, -1].clamp_min(torch.finfo(s.dtype).tiny)


def with_exact_cond(res: LstsqResult, mask: torch.Tensor) -> LstsqResult:
    """``res`` with cond found exactly (:func:`exact_cond`) for the episodes ``mask (batch,)``
    whose solve only bracketed it (unchanged where it has no bracket)."""
    br = res.bracket
    if br is None:
        return res
    idx = torch.nonzero(mask.to(br.exact.device) & ~br.exact).flatten()
    if not len(idx):
        return res
    exact = exact_cond(br, idx).to(res.cond.dtype)
    cond, lo, hi, known = res.cond.clone(), br.lo.clone(), br.hi.clone(), br.exact.clone()
    cond[idx] = lo[idx] = hi[idx] = exact
    known[idx] = True
    return res._replace(cond=cond, bracket=br._replace(lo=lo, hi=hi, exact=known))


def _bracket(A: torch.Tensor, R: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Bounds ``(batch,)`` on s_max and on 1/s_min of ``A (batch, rows, f) = Q R``, from norms that
    cost O(f^2) per episode beyond R^-1: s_max lies between max(|A|_F / sqrt(f), max |r_jj|) and
    the Frobenius norm |A|_F = |R|_F; 1/s_min = |R^-1|_2 between the largest row norm of R^-1 and
    its Frobenius norm."""
    f = R.shape[-1]
    fro = torch.linalg.vector_norm(A.flatten(1), dim=-1)
    diag = R.diagonal(dim1=-2, dim2=-1).abs().amax(-1)
    eye = torch.eye(f, dtype=R.dtype, device=R.device).expand_as(R)
    # R^-T by a triangular solve that reads R's triangle only, transposed in place (no copy)
    rows = torch.linalg.vector_norm(torch.linalg.solve_triangular(R.mT, eye, upper=False), dim=1)
    return torch.maximum(fro / f ** 0.5, diag), fro, rows.amax(-1), torch.linalg.vector_norm(rows, dim=-1)


def rank_cutoff(s: torch.Tensor, rows: int | torch.Tensor, cols: int, rtol: float | None = None) -> torch.Tensor:
    """Absolute cut-off ``(batch, 1)`` for singular values ``s (batch, k)`` (descending) of a
    ``rows x cols`` matrix (``rows``: an int, or ``(batch,)`` per episode): ``rtol s_max``, or
    by default ``eps max(rows, cols) s_max``."""
    return _relative_cutoff(s, rows, cols, rtol) * s[..., :1]


def _relative_cutoff(s: torch.Tensor, rows: int | torch.Tensor, cols: int,
                    rtol: float | None = None) -> float | torch.Tensor:
    """:func:`rank_cutoff` relative to s_max: ``rtol``, or ``eps max(rows, cols)`` in ``s``'s
    dtype (a float, or ``(batch, 1)`` where ``rows`` is per episode)."""
    if rtol is not None:
        return float(rtol)
    if isinstance(rows, torch.Tensor):
        return torch.finfo(s.dtype).eps * rows.to(s.device).clamp_min(cols).to(s.dtype).unsqueeze(-1)
    return torch.finfo(s.dtype).eps * max(rows, cols)


def equilibrated_constraints(constraints: torch.Tensor, col_scale: torch.Tensor) -> torch.Tensor:
    """``(batch, e, f)``: the rows ``E' D^-1`` (each normalized) that append the exact invariants
    ``constraints (batch, f, e)`` to a system equilibrated by ``col_scale (batch, f)``."""
    tiny = torch.finfo(col_scale.dtype).tiny
    Cs = constraints.to(col_scale.dtype) / col_scale.unsqueeze(-1)          # E' D^-1 theta_s = 0
    return (Cs / Cs.norm(dim=1, keepdim=True).clamp_min(tiny)).transpose(-1, -2)


def solve_bellman_lstsq(Phi: torch.Tensor, Y: torch.Tensor, *, rank_rtol: float | None = None,
                        constraints: torch.Tensor | None = None,
                        ninputs: int | None = None, weak: bool = False, stash: dict | None = None,
                        data_rows: torch.Tensor | None = None, col_max: torch.Tensor | None = None,
                        estimate_cond: bool = False) -> LstsqResult:
    """Solve every episode's system in one ``torch.linalg.lstsq`` call (gels, QR) on the episodes
    of full rank, and one SVD with vectors on those that lose rank beyond their invariants.

    With ``estimate_cond`` the rank is decided from a QR instead of the singular values of
    every system: where bounds on cond from norms of R and R^-1 (:class:`CondBracket`) certify
    full rank and no weak direction, the episode reports an estimate of cond (the bracket's
    geometric mean); the others take the singular values as without it, so rank, lost and weak
    directions are decided as there, and the solution is gels' in both. ``res.bracket`` then
    lets the caller find cond exactly (:func:`exact_cond`) where a decision needs it. (Solving
    from that QR as well, Q'b and a back substitution, rounds otherwise than gels at some sizes,
    within eps cond: enough to move the iteration at which a stopping rule set below the
    resolution fires, 8 against 30 iterations in a review's reproducer; so gels solves.)

    Args:
        Phi: ``(batch, rows, f)`` features; row r of episode b uses only episode b's data.
        Y: ``(batch, rows)`` targets.
        rank_rtol: override of the cut-off (:func:`rank_cutoff`); None: from precision.
        constraints: ``(batch, f, e)`` exact invariants (unscaled theta coordinates, zero
            columns allowed) that the solution is made orthogonal to.
        ninputs: m, to tell which lost directions reach K (needed for ``null``).
        weak: also return the weakest kept directions.
        stash: a dict that receives what :func:`weakest_of` needs to find them later for some
            episodes (the equilibrated system, its singular values and rank), when not ``weak``.
        data_rows, col_max: ``Phi``, ``Y`` stand for ``data_rows (batch,)`` rows whose max|Phi| per
            column is ``col_max (batch, f)``: ``Phi`` the triangular factor of those rows and ``Y``
            their ``Q'Y`` (:mod:`.kept_rows`). Equilibration and the rank cut-off are then those of
            the rows themselves.
        estimate_cond: decide rank from a QR and bounds on cond where they suffice (above).
    """
    batch, rows, f = Phi.shape
    tiny = torch.finfo(Phi.dtype).tiny
    col_max = _abs_max(Phi) if col_max is None else col_max                # (batch, f)
    y_max = _abs_max(Y.unsqueeze(-1))[..., 0]                              # (batch,)
    # max|.| carries NaN and Inf, so the episodes with non-finite data are read off it
    finite = torch.isfinite(col_max).all(-1) & torch.isfinite(y_max)
    all_finite = bool(finite.all())
    if not all_finite:
        keep = finite.reshape(-1, 1, 1)
        Phi = torch.where(keep, Phi, torch.zeros_like(Phi))
        Y = torch.where(keep[..., 0], Y, torch.zeros_like(Y))
        col_max = torch.where(keep[..., 0], col_max, torch.zeros_like(col_max))
        y_max = torch.where(finite, y_max, torch.zeros_like(y_max))
    col_scale = torch.where(col_max > 0, col_max, torch.ones_like(col_max))
    y_scale = y_max.unsqueeze(-1).clamp_min(tiny)                          # (batch, 1)
    ncon = constraints.shape[-1] if constraints is not None else 0
    used = rows + ncon
    # The equilibrated system [Phi D^-1; E' D^-1 normalized] in one buffer, with zero rows (which
    # change neither the solution nor the singular values) up to episode blocks of a multiple of
    # 64 bytes: LAPACK's QR rounds differently on differently aligned blocks (measured: 1e-15 at
    # odd positions for 201 x 190), and an episode must solve alike at any position of any batch
    # (active-only subsets, shards).
    pad = next(p for p in range(8) if (used + p) * f % 8 == 0) if used >= f else 0
    grad = Phi.requires_grad or Y.requires_grad
    Cs = Phi.new_zeros(batch, 0, f)
    if ncon:
        Cs = equilibrated_constraints(constraints, col_scale)              # (batch, ncon, f)
    if grad:                      # out= and in-place writes record no graph: the same system by cat
        A = torch.cat([Phi / col_scale.unsqueeze(1), Cs, Phi.new_zeros(batch, pad, f)], 1)
        b = torch.cat([Y / y_scale, Y.new_zeros(batch, ncon + pad)], 1)
    else:
        A = torch.empty(batch, used + pad, f, dtype=Phi.dtype, device=Phi.device)
        torch.div(Phi, col_scale.unsqueeze(1), out=A[:, :rows])
        A[:, rows:used] = Cs
        A[:, used:] = 0.0
        b = torch.zeros(batch, used + pad, dtype=Y.dtype, device=Y.device)
        torch.div(Y, y_scale, out=b[:, :rows])
    qr_path = estimate_cond and not grad and used >= f and data_rows is None
    if qr_path:
        smax_lo, smax_hi, inv_lo, inv_hi = _bracket(A, torch.geqrf(A)[0][:, :f])
        lo, hi = smax_lo * inv_lo, smax_hi * inv_hi
        rel = _relative_cutoff(A, used, f, rank_rtol)         # the cut-off rank_cutoff applies below
        sure = finite & torch.isfinite(hi) & (RANK_MARGIN * rel * hi < 1) & (WEAK_MARGIN * WEAK_RTOL * hi < 1)
        # Singular values only where the bounds leave the rank or a weak direction in doubt; the
        # others stand in as ones (full rank, none weak) and report the estimate below.
        s = torch.ones(batch, f, dtype=A.dtype, device=A.device)
        doubt = torch.nonzero(~sure).flatten()
        if len(doubt):
            s[doubt] = torch.linalg.svdvals(A[doubt])
    else:
        s = torch.linalg.svdvals(A)
    cut = rank_cutoff(s, used if data_rows is None else data_rows + ncon, f, rank_rtol)
    rank = (s > cut).sum(-1)
    full = rank == f
    null = None
    # One SVD with vectors, only for the episodes that need one: those that lose rank (their
    # minimum-norm solution and lost directions) and, if asked, those with a weak direction.
    # V is needed whole (f x f); U only as far as rows < f forces full matrices.
    deficient = ~full & finite
    weak_rows = _weak_rows(s, rank) & finite if weak else torch.zeros_like(finite)
    svd_idx = torch.nonzero(deficient | weak_rows).flatten()
    if len(svd_idx):
        U_all, sv_all, Vh_all = torch.linalg.svd(A[svd_idx], full_matrices=A.shape[1] < f)
        slot = torch.full((batch,), -1, dtype=torch.long, device=A.device)
        slot[svd_idx] = torch.arange(len(svd_idx), device=A.device)
    sol = _full_rank_solve(A, b, full, in_place=not grad)
    if bool(deficient.any()):
        idx = torch.nonzero(deficient).flatten()
        U, sv, Vh = (t[slot[idx]] for t in (U_all, sv_all, Vh_all))
        inv = torch.where(sv > cut[idx], 1.0 / sv.clamp_min(tiny), torch.zeros_like(sv))
        k = sv.shape[-1]
        coef = inv * (U[..., :k].transpose(-1, -2) @ b[idx].unsqueeze(-1))[..., 0]
        sol[idx] = (Vh[:, :k].transpose(-1, -2) @ coef.unsqueeze(-1))[..., 0]
        basis = torch.zeros(batch, f, f, dtype=A.dtype, device=A.device)
        count = torch.zeros(batch, dtype=torch.long, device=A.device)
        gain_det = torch.ones(batch, dtype=torch.bool, device=A.device)
        l = int(round((-1 + (1 + 8 * f) ** 0.5) / 2))
        part = lost_directions(Vh, col_scale[idx], rank[idx], ninputs or 1, l)
        basis[idx], count[idx], gain_det[idx] = part.basis, part.count, part.gain_determined
        null = NullSpace(basis, count, gain_det)
    theta = sol * y_scale / col_scale
    if null is not None:
        # minimum norm in the unscaled coordinates (as along the invariants), and a feature that
        # is zero on all rows says nothing: its coefficient is 0, not unscaled rounding
        lost = null.count > 0
        theta = torch.where(lost.unsqueeze(-1), project_out(theta, null.basis), theta)
        theta = torch.where(lost.unsqueeze(-1) & (col_max == 0), torch.zeros_like(theta), theta)
    kept = torch.gather(s, -1, (rank - 1).clamp(0, s.shape[-1] - 1).unsqueeze(-1))[..., 0]
    cond = s[..., 0] / kept.clamp_min(tiny)
    if constraints is None:                    # fewer rows than unknowns: rank deficient by design
        if data_rows is None and rows < f:
            cond = torch.full_like(cond, float("inf"))
        elif data_rows is not None:
            cond = torch.where(data_rows.to(cond.device) < f, torch.full_like(cond, float("inf")), cond)
    bracket = None
    if qr_path:
        cond = torch.where(sure, (lo * hi).sqrt(), cond)
        rows_of = torch.where(sure, torch.arange(batch, device=A.device), torch.full_like(rank, -1))
        bracket = CondBracket(torch.where(sure, lo, cond), torch.where(sure, hi, cond), ~sure, A, rows_of)
    ncons = (constraints.abs().sum(1) > 0).sum(-1) if constraints is not None else torch.zeros_like(rank)
    if not all_finite:
        theta = torch.where(finite.unsqueeze(-1), theta, torch.zeros_like(theta))
    weak_dirs = weak_size = None
    if weak:
        idx = torch.nonzero(weak_rows).flatten()
        svd = (sv_all[slot[idx]], Vh_all[slot[idx]]) if len(idx) else None
        weak_dirs, weak_size = _weakest(A, rank, col_scale, idx, svd)
    if not all_finite:
        sol = torch.where(finite.unsqueeze(-1), sol, torch.zeros_like(sol))
    if stash is not None:
        stash.update(A=A, s=s, rank=rank, col_scale=col_scale, finite=finite)
    return LstsqResult(theta, rank - ncons.to(rank.device), cond, finite, null, weak_dirs, weak_size, sol, bracket)


def _full_rank_solve(A: torch.Tensor, b: torch.Tensor, full: torch.Tensor, in_place: bool = True) -> torch.Tensor:
    """``(batch, f)``: the QR (gels) solution of ``A (batch, r, f) x = b (batch, r)`` for the
    episodes ``full (batch,)``, zero elsewhere. Not gelsy: torch leaves its pivot array
    uninitialized, so its results differ from call to call (pytorch#187411); CUDA offers only gels.
    With at most half the episodes short of full rank (and ``in_place``), those are swapped for
    [I; 0] (restored after) rather than the others copied out: a batch of a gigabyte (order 8,
    4,096 episodes) is not copied."""
    gels = lambda M, y: torch.linalg.lstsq(M, y.unsqueeze(-1), driver="gels").solution[..., 0]  # noqa: E731
    if bool(full.all()):
        return gels(A, b)
    rest = torch.nonzero(~full).flatten()
    if 2 * len(rest) > full.shape[0] or not in_place:
        sol = torch.zeros_like(A[..., 0, :])
        idx = torch.nonzero(full).flatten()
        if len(idx):
            sol[idx] = gels(A[idx], b[idx])
        return sol
    saved = A[rest]
    A[rest] = torch.eye(A.shape[1], A.shape[2], dtype=A.dtype, device=A.device)
    sol = gels(A, torch.where(full.unsqueeze(-1), b, torch.zeros_like(b)))
    A[rest] = saved
    sol[rest] = 0.0
    return sol


def _abs_max(X: torch.Tensor) -> torch.Tensor:
    """``max|X|`` over dim 1 of ``X (batch, rows, f)`` -> ``(batch, f)``, as max(max X, -min X):
    the same numbers without the temporary ``|X|`` (NaN and Inf carry through)."""
    return torch.maximum(X.amax(dim=1), -X.amin(dim=1))


def weakest_of(stash: dict, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The weak directions ``(len(idx), f, MAX_WEAK)`` and sizes ``(len(idx), MAX_WEAK)`` of the
    episodes ``idx`` of a solve that filled ``stash``: the numbers ``weak=True`` gives them."""
    A, s, rank = stash["A"][idx], stash["s"][idx], stash["rank"][idx]
    rows = torch.nonzero(_weak_rows(s, rank) & stash["finite"][idx]).flatten()
    svd = torch.linalg.svd(A[rows], full_matrices=A.shape[1] < A.shape[-1])[1:] if len(rows) else None
    return _weakest(A, rank, stash["col_scale"][idx], rows, svd)


def _weak_rows(s: torch.Tensor, rank: torch.Tensor) -> torch.Tensor:
    """``(batch,)`` True where a kept singular value of ``s (batch, k)`` is below ``WEAK_RTOL s_max``."""
    rel = s / s[..., :1].clamp_min(torch.finfo(s.dtype).tiny)
    kept = torch.arange(s.shape[-1], device=s.device).unsqueeze(0) < rank.unsqueeze(-1)
    return (kept & (rel < WEAK_RTOL)).any(-1)


def _weakest(A, rank, col_scale, idx, svd):
    """The ``MAX_WEAK`` weakest kept directions of the episodes ``idx`` (those with one below
    ``WEAK_RTOL``), from their singular values and right vectors ``svd = (sv, Vh)``."""
    batch, _, f = A.shape
    dirs = torch.zeros(batch, f, MAX_WEAK, dtype=A.dtype, device=A.device)
    size = torch.full((batch, MAX_WEAK), float("nan"), dtype=A.dtype, device=A.device)
    if not len(idx):
        return dirs, size
    sv, Vh = svd
    r = rank[idx]
    for c in range(MAX_WEAK):               # the c-th weakest kept: index rank - 1 - c
        j = (r - 1 - c).clamp_min(0)
        v = torch.gather(Vh, 1, j.reshape(-1, 1, 1).expand(-1, 1, f))[:, 0] / col_scale[idx]
        ok = (r - 1 - c >= 0) & (torch.gather(sv, 1, j.unsqueeze(-1))[:, 0] < WEAK_RTOL * sv[:, 0])
        dirs[idx, :, c] = torch.where(ok.unsqueeze(-1), v / v.norm(dim=-1, keepdim=True), torch.zeros_like(v))
        size[idx, c] = torch.where(ok, torch.gather(sv, 1, j.unsqueeze(-1))[:, 0] / sv[:, 0],
                                   torch.full_like(sv[:, 0], float("nan")))
    return dirs, size
