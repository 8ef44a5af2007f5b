"""What the data cannot determine: exact invariants and lost rank of the Bellman least squares.

A direction ``v`` in feature space with ``Phi v = 0`` is a quadratic relation among the entries
of z that holds on every row of the data. Two kinds are told apart:

* **exact invariants**, identically zero on every possible trajectory, found from the structure:
  (1) the exosystem's quadratic invariants, from ``(F, w0)`` alone (for two harmonics, q = 4,
  ``(w1^2 + w2^2) / c1 - (w3^2 + w4^2) / c2 = 0``: each harmonic keeps its amplitude); (2) every
  product ``(n'z) z_j`` of a linear relation ``n'z = 0`` that holds to rounding on every row and
  does not involve u[k] (a redundant window with pN > n: the outputs are a linear function of
  x[k-N] and the inputs; a reference state confined to a subspace). Linear relations are far
  better conditioned than quadratic ones (their singular values are the square roots), so a
  cut-off at rounding level separates them from weak excitation. Along an invariant H is not
  determined; the solve removes it (minimum norm in the unscaled theta coordinates, the same in
  every iteration), and no invariant reaches the policy on the data it can meet: a relation
  without u[k] changes ``K zp`` only by multiples of ``n'zp = 0``.
* **lost rank** beyond those: singular values below what the working precision resolves
  (:func:`torch_msql.learning.lstsq.rank_cutoff`). These are missing excitation; when they
  reach K (the features that contain u[k]) K is not determined (``rank_deficient``).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .features import kernel_to_theta, theta_to_kernel

__all__ = ["NullSpace", "Invariants", "exosystem_invariants", "exact_invariants", "lost_directions",
           "nonzero_columns", "project_out", "z_labels", "describe_direction", "gain_features", "output_lags",
           "difference_share", "GAIN_TOL"]

# A null direction whose part on the u[k] features (unit vector in the equilibrated coordinates
# that the solver sees) is above this reaches K. Structural directions measured here sit at
# 1e-14..1e-12; directions of genuinely missing excitation (no probing) are of order one.
GAIN_TOL = 1e-6
# Generators of the invariant subspace are linearly dependent by construction (the product of two
# relations arises twice); singular values of the generator matrix below this, relative, are
# those dependencies (about 1e-16) and not directions of their own.
GENERATOR_RTOL = 1e-8


class Invariants(NamedTuple):
    """``basis (batch, f, e)``: orthonormal exact invariants in unscaled theta coordinates (zero
    columns beyond ``count (batch,)``); ``linear (batch,)``: how many linear relations of z
    they come from; ``exo (batch,)``: how many are quadratic invariants of the exosystem."""

    basis: torch.Tensor
    count: torch.Tensor
    linear: torch.Tensor
    exo: torch.Tensor


class NullSpace(NamedTuple):
    """Lost rank beyond the invariants: ``basis (batch, f, f)`` unit directions in unscaled theta
    coordinates (zero columns where determined); ``count (batch,)``; ``gain_determined
    (batch,)``: no lost direction reaches K."""

    basis: torch.Tensor
    count: torch.Tensor
    gain_determined: torch.Tensor


def gain_features(l: int, ninputs: int, device=None) -> torch.Tensor:
    """``(f,)`` bool: the features ``z_i z_k`` that contain u[k] (the last ``ninputs`` of z)."""
    _, k = torch.triu_indices(l, l, device=device)
    return k >= l - ninputs


def _orthonormal(generators: torch.Tensor, rtol: float = GENERATOR_RTOL):
    """Orthonormal basis ``(batch, f, g)`` of the span of ``generators (batch, f, g)`` (zero
    columns beyond the rank) and the rank ``(batch,)``."""
    if generators.shape[-1] == 0:
        return generators, torch.zeros(generators.shape[0], dtype=torch.long, device=generators.device)
    U, s, _ = torch.linalg.svd(generators, full_matrices=False)
    keep = s > rtol * s[..., :1].clamp_min(torch.finfo(s.dtype).tiny)
    return U * keep.unsqueeze(-2), keep.sum(-1)


def exosystem_invariants(F: torch.Tensor, w0: torch.Tensor, l: int, offset: int) -> torch.Tensor:
    """Quadratic invariants of the reference generator as theta directions ``(batch, f, d)``,
    ``d = q(q+1)/2`` (zero columns where there are fewer).

    The quadratic features of w evolve linearly, so the span of their orbit from ``w0`` is the
    span of its first ``d`` iterates; a vector orthogonal to all of them is a quadratic form of
    w that vanishes at every step, on every row the learner can see. ``offset``: index of w's
    first entry in z (``F (batch, q, q)``, ``w0 (batch, q)``).
    """
    batch, q = w0.shape
    d = q * (q + 1) // 2
    if q == 0:                                  # no reference state (the servo formulation)
        return torch.zeros(batch, l * (l + 1) // 2, 0, dtype=w0.dtype, device=w0.device)
    iq, kq = torch.triu_indices(q, q, device=w0.device)
    w, cols = w0, []
    for _ in range(d + 1):
        wq = w[..., iq] * w[..., kq]
        cols.append(wq / wq.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(w.dtype).tiny))
        w = (F @ w.unsqueeze(-1))[..., 0]
    krylov = torch.stack(cols, -1)                                          # (batch, d, d + 1)
    U, s, _ = torch.linalg.svd(krylov, full_matrices=True)
    size = torch.cat([s, torch.zeros(batch, max(0, d - s.shape[-1]), dtype=s.dtype, device=s.device)], -1)[..., :d]
    eps = torch.finfo(w0.dtype).eps
    null = size <= eps * (d + 1) * s[..., :1] * 10                          # (batch, d)
    P = U * null.unsqueeze(-2)                                              # (batch, d, d) forms in wq
    # a form sum_(i<=k) P_ik w_i w_k is the theta direction with those entries at the w-w features
    i, k = torch.triu_indices(l, l, device=w0.device)
    index = {(int(a), int(b)): j for j, (a, b) in enumerate(zip(i.tolist(), k.tolist()))}
    rows = torch.tensor([index[(offset + a, offset + b)] for a, b in zip(iq.tolist(), kq.tolist())],
                        device=w0.device)
    out = torch.zeros(batch, l * (l + 1) // 2, d, dtype=w0.dtype, device=w0.device)
    out[:, rows, :] = P
    return out


def exact_invariants(z: torch.Tensor, exo: torch.Tensor, ninputs: int, *, rows: torch.Tensor | None = None,
                     scale: torch.Tensor | None = None) -> Invariants:
    """The exact invariants of one iteration's rows ``z (batch, rows, l)`` together with the
    exosystem's ``exo (batch, f, d)`` (:func:`exosystem_invariants`). With ``rows (batch,)`` and
    ``scale (batch, l)``, ``z (batch, l, l)`` is instead the triangular factor of that many rows
    and ``scale`` their max|z| per entry (:mod:`.kept_rows`): the same singular values and vectors."""
    batch, nrows, l = z.shape
    eps = torch.finfo(z.dtype).eps
    tiny = torch.finfo(z.dtype).tiny
    z = torch.where(torch.isfinite(z), z, torch.zeros_like(z))
    if scale is None:
        scale = z.abs().amax(1)                                             # (batch, l)
    else:
        scale = torch.where(torch.isfinite(scale), scale, torch.zeros_like(scale))
    scale = torch.where(scale > 0, scale, torch.ones_like(scale))
    zs = z / scale.unsqueeze(1)
    s = torch.linalg.svdvals(zs)
    size = torch.cat([s, torch.zeros(batch, max(0, l - s.shape[-1]), dtype=s.dtype, device=s.device)], -1)
    # rounding of the entries of z: relative eps each, times the number of terms in a row or
    # column of the SVD (the rank cut-off of numpy and LAPACK's drivers)
    if rows is None:
        null = size <= eps * max(nrows, l) * s[..., :1]
    else:
        null = size <= eps * rows.clamp_min(l).to(s.dtype).unsqueeze(-1) * s[..., :1]
        nrows = l
    # right singular vectors only where there is a null direction: all of V (its null columns),
    # U only as far as rows < l forces full matrices
    V = torch.zeros(batch, l, l, dtype=z.dtype, device=z.device)            # (batch, l, l)
    some = torch.nonzero(null.any(-1)).flatten()
    if len(some):
        V[some] = torch.linalg.svd(zs[some], full_matrices=nrows < l)[2].transpose(-1, -2)
    linear = null & (V[:, l - ninputs:, :].abs().amax(1) <= GAIN_TOL)       # no u[k] in it
    n = V / scale.unsqueeze(-1)                                             # unscaled relations
    n = n / n.norm(dim=1, keepdim=True).clamp_min(tiny)
    # products (n'z) z_j: S = (n e_j' + e_j n') / 2 for every j, for the relations of any episode
    used = torch.nonzero(linear.any(0)).flatten()
    eye = torch.eye(l, dtype=z.dtype, device=z.device)
    nl = (n * linear.unsqueeze(1))[..., used]                               # (batch, l, c)
    prod = torch.einsum("bic,jk->bcjik", nl, eye)                           # n_i [j == k] -> S_ik
    prod = 0.5 * (prod + prod.transpose(-1, -2))                            # (batch, c, j, l, l)
    gens = kernel_to_theta(prod).reshape(batch, -1, l * (l + 1) // 2).transpose(1, 2)   # (batch, f, c l)
    gens = torch.cat([gens, exo.to(gens.dtype)], -1)
    if gens.shape[-1] == 0 or not bool((gens != 0).any()):
        empty = torch.zeros(batch, gens.shape[1], 0, dtype=z.dtype, device=z.device)
        zero = torch.zeros(batch, dtype=torch.long, device=z.device)
        return Invariants(empty, zero, linear.sum(-1), zero)
    basis, count = _orthonormal(gens)
    exo_count = _orthonormal(exo)[1] if exo.shape[-1] else torch.zeros_like(count)
    return Invariants(basis, count, linear.sum(-1), exo_count)


def lost_directions(Vh: torch.Tensor, col_scale: torch.Tensor, rank: torch.Tensor, ninputs: int,
                    l: int) -> NullSpace:
    """The right singular vectors ``Vh (batch, f, f)`` of the equilibrated system beyond
    ``rank (batch,)``, unscaled with ``col_scale (batch, f)``."""
    batch, f, _ = Vh.shape
    V = Vh.transpose(-1, -2)
    lost = torch.arange(f, device=V.device).unsqueeze(0) >= rank.to(V.device).reshape(-1, 1)
    on_gain = gain_features(l, ninputs, V.device)
    reach = (V[:, on_gain, :].norm(dim=1) > GAIN_TOL) & lost
    basis = V / col_scale.unsqueeze(-1)
    basis = basis / basis.norm(dim=1, keepdim=True).clamp_min(torch.finfo(V.dtype).tiny)
    return NullSpace(basis * lost.unsqueeze(1), lost.sum(-1), ~reach.any(-1))


def nonzero_columns(basis: torch.Tensor) -> torch.Tensor:
    """``basis (batch, f, e)`` without the columns that are zero in every episode (they span
    nothing)."""
    return basis[..., (basis != 0).any(1).any(0)]


def project_out(theta: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """``theta (batch, f)`` without its component in the span of ``basis (batch, f, e)``.

    Only the episodes with a nonzero column and only the columns nonzero in one of them enter
    the pseudo-inverse (a zero column adds nothing to the span; bases are mostly zero padding,
    up to f x f where lost rank is allowed for)."""
    rows = torch.nonzero((basis != 0).any(-1).any(-1)).flatten()
    if not len(rows):
        return theta
    part = nonzero_columns(basis[rows])
    coef = torch.linalg.pinv(part) @ theta[rows].unsqueeze(-1)
    out = theta.clone()
    out[rows] = theta[rows] - (part @ coef)[..., 0]
    return out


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


def output_lags(labels: list[str]) -> list[list[int]]:
    """Per output channel, the indices in z of its window samples ``y(k-1) ... y(k-N)`` (read
    from :func:`z_labels`' names)."""
    channels: dict[str, list[int]] = {}
    for j, label in enumerate(labels):
        if label.startswith("y") and "(k-" in label:
            channels.setdefault(label.split("(")[0], []).append(j)
    return list(channels.values())


def difference_share(v: torch.Tensor, labels: list[str]) -> torch.Tensor:
    """``(batch,)``: how much of the quadratic relation ``v (batch, f)`` (theta coordinates, on
    the z named ``labels``) involves differences of consecutive samples of one output.

    The relation is the form ``z' M z`` (``M (l, l)``); the differences of output channel c span
    its window ``y_c(k-1) ... y_c(k-N)`` less the constant window, ``P`` projects on them and
    ``Q = I - P``. The share is ``1 - |Q M Q|_F / |M|_F``, the part of M that has a difference
    on at least one side: 1 for ``(y(k-1) - y(k-2))^2`` and for ``(y(k-2) - y(k-3)) u(k)`` (the
    servo window's lost directions), 1 - 1/sqrt(N) for ``y(k-1) u(k)``, 0 for a relation without
    outputs. A signal sampled fast against its dynamics nearly repeats from one sample to the
    next, so its differences are what the data excite least."""
    l = len(labels)
    P = torch.zeros(l, l, dtype=torch.float64)
    for lags in output_lags(labels):
        idx = torch.tensor(lags)
        P[idx.unsqueeze(-1), idx] = torch.eye(len(lags), dtype=torch.float64) - 1.0 / len(lags)
    Q = torch.eye(l, dtype=torch.float64) - P
    M = theta_to_kernel(v.detach().cpu().double(), l)
    size = torch.linalg.matrix_norm(M).clamp_min(torch.finfo(torch.float64).tiny)
    return 1.0 - torch.linalg.matrix_norm(Q @ M @ Q) / size
