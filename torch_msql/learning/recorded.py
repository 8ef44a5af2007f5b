"""Bellman rows from a recorded log instead of a simulator (``torch-msql fit``).

A log holds, per episode and sample k, the applied input ``u[k]``, the output ``y[k]``, the
reference ``r[k]`` and the reference generator's state ``w[k]``, with arrays
``u (batch, T, m)``, ``y (batch, T, p)``, ``r (batch, T, p)``, ``w (batch, T, q)``. The
windows ``zp[k] = [u[k-1]; ...; u[k-N]; y[k-1]; ...; y[k-N]; w[k-N]]`` exist for k = N .. T,
so the log gives T - N one-step rows

    z[k] = [zp[k]; u[k]],   cost U[k] = e'Qe + u'Ru (e = y[k] - r[k]),   zp_end = zp[k+1]

the :class:`~.rollouts.Transitions` that the learners' :meth:`learn` takes (discount gamma).
One-step rows are off-policy-correct: the greedy target ``gamma zp[k+1]' H(K) zp[k+1]`` of value
iteration and policy iteration's evaluation never use an action after u[k]. Multistep targets
would use the recorder's actions in place of the evaluated policy's (biased, SPEC section 6).

:class:`RecordedProblem` stands where the learners read their :class:`TrackingProblem`: sizes,
cost, discount and the reference generator (F and Cr estimated from the logged w and r), and
nothing to simulate. :func:`missing_excitation` says which directions the log leaves unexcited.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from ..system.exosystem import Exosystem
from ..system.problem import WindowSizes, weight_matrix
from ..system.reconstruction import WindowedReconstruction
from .features import num_features, quadratic_features
from .identifiability import GAIN_TOL, describe_direction, exact_invariants, exosystem_invariants, z_labels
from .lstsq import solve_bellman_lstsq
from .rollouts import Transitions

__all__ = ["RecordedSizes", "RecordedProblem", "recorded_problem", "recorded_transitions",
           "fit_exosystem", "missing_excitation"]


class RecordedSizes(NamedTuple):
    """What the learners read from ``problem.plant`` on recorded data: its sizes, no dynamics."""

    ninputs: int
    noutputs: int


@dataclass
class RecordedProblem(WindowSizes):
    """The part of :class:`~torch_msql.system.problem.TrackingProblem` that learning from rows
    uses: ``plant`` (sizes only), ``exo`` (F, w0, Cr from the log), ``Q (batch, p, p)``,
    ``R (batch, m, m)``, ``gamma (batch,)``, the window N; ``x0 (batch, 0)`` only carries the
    dtype and device (there is no plant state). ``noise`` is None: the log is what it is."""

    plant: RecordedSizes
    exo: Exosystem
    Q: torch.Tensor
    R: torch.Tensor
    gamma: torch.Tensor
    recon: WindowedReconstruction
    x0: torch.Tensor
    noise: None = None
    episodes: None = None          # global episode indices (keyed draws): the log's own order

    @property
    def batch(self) -> int:
        return self.gamma.shape[0]


def fit_exosystem(w: torch.Tensor, r: torch.Tensor) -> tuple[Exosystem, torch.Tensor, torch.Tensor]:
    """The reference generator of a log by least squares, ``w[k+1] = F w[k]`` and ``r[k] = Cr w[k]``
    (minimum norm where w does not span its space), from ``w (batch, T, q)``, ``r (batch, T, p)``.

    Returns the :class:`Exosystem` (``w0`` = the first logged w) and the relative residuals
    ``(batch,)`` of both fits, max|w[k+1] - F w[k]| / max|w| and max|r - Cr w| / max|r|."""
    tiny = torch.finfo(w.dtype).tiny
    F = torch.linalg.pinv(w[:, :-1]) @ w[:, 1:]                 # (batch, q, q) = F'
    Cr = torch.linalg.pinv(w) @ r                                # (batch, q, p) = Cr'
    res_w = (w[:, :-1] @ F - w[:, 1:]).abs().flatten(1).amax(-1) / w.abs().flatten(1).amax(-1).clamp_min(tiny)
    res_r = (w @ Cr - r).abs().flatten(1).amax(-1) / r.abs().flatten(1).amax(-1).clamp_min(tiny)
    return Exosystem(F.transpose(1, 2), w[:, 0], Cr.transpose(1, 2)), res_w, res_r


def recorded_problem(exo: Exosystem, ninputs: int, Q, R, gamma: torch.Tensor, window: int) -> RecordedProblem:
    """``Q``, ``R``: a scalar (times the identity) or a ``(p, p)`` / ``(m, m)`` matrix;
    ``gamma (batch,)``; ``exo`` with the same batch (or one, shared)."""
    like = dict(dtype=gamma.dtype, device=gamma.device)
    batch, p, q = gamma.shape[0], exo.Cr.shape[-2], exo.nstates
    if exo.batch != batch:
        exo = Exosystem(exo.F.expand(batch, q, q), exo.w0.expand(batch, q), exo.Cr.expand(batch, p, q))
    Qm = weight_matrix(torch.as_tensor(Q, **like), p).expand(batch, p, p).clone()
    Rm = weight_matrix(torch.as_tensor(R, **like), ninputs).expand(batch, ninputs, ninputs).clone()
    recon = WindowedReconstruction(window, ninputs, p, q)
    return RecordedProblem(RecordedSizes(ninputs, p), exo, Qm, Rm, gamma, recon, torch.zeros(batch, 0, **like))


def _windows(u: torch.Tensor, y: torch.Tensor, w: torch.Tensor, N: int) -> torch.Tensor:
    """``zp[k]`` for k = N .. T: ``(batch, T - N + 1, mN + pN + q)``, newest first."""
    T = u.shape[1]
    ubar = [u[:, N - 1 - i:T - i] for i in range(N)]             # u[k-1-i] for k = N .. T
    ybar = [y[:, N - 1 - i:T - i] for i in range(N)]
    return torch.cat([*ubar, *ybar, w[:, :T - N + 1]], -1)


def recorded_transitions(problem: RecordedProblem, u: torch.Tensor, y: torch.Tensor, r: torch.Tensor,
                         w: torch.Tensor) -> tuple[Transitions, torch.Tensor]:
    """The log's T - N one-step rows (module doc) and the size of its windows ``(batch,)``
    (max|zp|, the learners' signal scale). Arrays ``(batch, T, dim)``."""
    N = problem.window
    zps = _windows(u, y, w, N)
    e = y - r
    U = torch.einsum("bti,bij,btj->bt", e, problem.Q, e) + torch.einsum("bti,bij,btj->bt", u, problem.R, u)
    z = torch.cat([zps[:, :-1], u[:, N:]], -1)
    data = Transitions(z, U[:, N:], zps[:, 1:], problem.gamma.clone(), 0)
    return data, zps.abs().flatten(1).amax(-1)


def _linear_relations(z: torch.Tensor, m: int) -> list[torch.Tensor]:
    """Exact linear relations ``n'z = 0`` of one episode's rows ``z (rows, l)`` that involve
    u[k] (unscaled, each with coefficient 1 on a u[k] entry where it can)."""
    rows, l = z.shape
    scale = z.abs().amax(0)
    scale = torch.where(scale > 0, scale, torch.ones_like(scale))
    _, s, Vh = torch.linalg.svd(z / scale, full_matrices=True)
    size = torch.cat([s, torch.zeros(max(0, l - s.shape[0]), dtype=s.dtype)])
    null = Vh[size <= torch.finfo(z.dtype).eps * max(rows, l) * s[0]] / scale     # (c, l)
    if not len(null):
        return []
    # reduced row echelon form pivoting on u[k] first, then from the end of zp, so that what is
    # left reads from u[k] and the newest inputs: "u1(k) - u1(k-1) = 0"
    order = [*range(l - m, l), *reversed(range(l - m))]
    basis = null[:, order].clone()
    out, row = [], 0
    for col in range(l):
        if row == basis.shape[0]:
            break
        piv = int(basis[row:, col].abs().argmax()) + row
        if basis[piv, col].abs() <= 1e-9 * basis.abs().max():
            continue
        basis[[row, piv]] = basis[[piv, row]]
        basis[row] = basis[row] / basis[row, col]
        others = torch.arange(basis.shape[0]) != row
        basis[others] -= basis[others, col:col + 1] * basis[row]
        row += 1
    for vec in basis[:row]:
        n = torch.zeros(l, dtype=z.dtype)
        n[order] = vec
        if float(n[l - m:].abs().max()) > GAIN_TOL * float(n.abs().max()):
            out.append(n)
    return out


def _describe_linear(n: torch.Tensor, labels: list[str], m: int) -> str:
    terms = []
    used = torch.nonzero(n.abs() > 1e-9 * n.abs().max()).flatten().tolist()
    for j in sorted(used, key=lambda j: (j < len(labels) - m, j)):     # u[k] first
        c = float(n[j])
        mag = "" if abs(abs(c) - 1) < 1e-9 else f"{abs(c):.4g} "
        sign = "-" if c < 0 else "+"
        terms.append((sign, f"{mag}{labels[j]}"))
    text = " ".join(f"{s} {t}" for s, t in terms)
    return (text[2:] if text.startswith("+ ") else "-" + text[2:]) + " = 0"


def missing_excitation(problem: RecordedProblem, data: Transitions) -> list[tuple[int, str]]:
    """Per episode that the log does not excite enough to determine K: ``(episode, what is
    missing)``, empty when every episode is fine.

    First the linear relations among the entries of z that involve u[k] (a constant or
    repeated input: ``u1(k) - u1(k-1) = 0``); else the quadratic features' lost rank beyond the
    structural invariants (:mod:`.identifiability`) where it reaches K, as the relations it
    expresses. The same cut-off as the learners' solve: what the working precision resolves."""
    m, l = problem.plant.ninputs, problem.nz
    r = problem.recon
    labels = z_labels(r.ninputs, r.noutputs, r.nexo, r.window)
    out = []
    for b in range(problem.batch):
        rel = _linear_relations(data.z[b].detach().cpu().double(), m)
        if rel:
            shown = "; ".join(_describe_linear(n, labels, m) for n in rel[:3])
            out.append((b, f"the entries of z = [zp; u(k)] obey {len(rel)} exact linear relation(s) "
                        f"with u(k) on every row: {shown}"))
    if out:
        return out
    exo = exosystem_invariants(problem.exo.F, problem.exo.w0, l, r.window * (r.ninputs + r.noutputs))
    inv = exact_invariants(data.z, exo, m)
    Phi = quadratic_features(data.z)
    res = solve_bellman_lstsq(Phi, data.cost, constraints=inv.basis, ninputs=m)
    if res.null is None:
        return []
    f = num_features(l)
    for b in torch.nonzero(~res.null.gain_determined).flatten().tolist():
        count = int(res.null.count[b])
        dirs = res.null.basis[b][:, :f]
        shown = [describe_direction(dirs[:, j], labels) for j in range(f) if bool((dirs[:, j] != 0).any())][:2]
        out.append((b, f"the quadratic features of z determine {f - count - int(inv.count[b])} of the "
                    f"{f - int(inv.count[b])} unknowns that the structure leaves (rank lost where it "
                    f"reaches K); missing: {'; '.join(shown)} (an input of two levels, such as a PRBS, keeps "
                    "u^2 constant: one-step rows cannot tell those products apart)"))
    return out
