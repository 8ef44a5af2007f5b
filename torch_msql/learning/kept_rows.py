"""One-step Bellman rows kept across iterations (``learner.reuse``), compressed to one triangular
factor, and the same factor for the fixed rows of a recorded log (``torch-msql fit``).

A one-step row of value iteration is ``z[k]' H^(j+1) z[k] = U[k] + gamma z'[k+1] H^j z[k+1]``
with ``z[k+1] = [zp[k+1]; -K^j zp[k+1]]``. Its features ``zbar(z[k])``, its utility and
``zp[k+1]`` were fixed when it was recorded; only the greedy action of the target changes with
``K^j``, and off policy that is correct (:mod:`.recorded`). So a row stays valid for every later
iteration once it is re-targeted. The target is linear in the target kernel through the
quadratic features of ``zp[k+1]``:

    gamma z'[k+1] H z[k+1] = gamma zbar_p(zp[k+1])' theta_p(G),   G = [I; -K]' H [I; -K]

so with ``Phi = zbar(z)`` (rows x f), ``Psi = zbar_p(zp[k+1])`` (rows x f_p) and the cost
column, the triangular factor of ``[Phi | Psi | U]`` holds everything any iteration needs:
its first f columns are R of ``Phi``, the rest ``Q'Psi`` and ``Q'U``, and ``Q'Y`` of every
target is ``Q'U + gamma Q'Psi theta_p(G)`` (f x f_p work, not rows x f). Rows are added by the
QR of ``[R_old; A_new]`` (only R's first f rows are kept: they depend on the Gram blocks of
Phi with every column alone, which add over rows). The factor of z itself is kept beside it for
the exact invariants (:func:`.identifiability.exact_invariants`), and the column maxima of Phi
and z for the equilibration, so that every rank and conditioning decision is that of a solve
on all the kept rows at once.

Collected rows far larger than the first collection's are weighted down (:func:`row_scales`;
a recorded log's rows are not): a row is a Bellman equation at any positive weight, so
noise-free the solution is the same. Unweighted, the rows of a collection under a gain that let
the signals grow 10^4 times outweighed all others 10^8 to 1, the kept system stayed near the
rank cut-off (cond 2e7) and every later update was rejected (benchmarks/noise_reuse.py's
diverging episode). Rows of ordinary size keep weight 1: under measurement noise a larger row
carries less errors-in-variables bias, and weighting every row by 1/|z| cost 3 to 6 times the
excess cost where the data are good (the same benchmark at probing 0.2 or noise 1e-4).

Multistep rows (N_j > 1) are not kept: their cost and ``z[k+N_j]`` come from N_j - 1 actions of
the policy of their own iteration, which a later iteration's target would have to replace.
"""

from __future__ import annotations

import re
from typing import NamedTuple

import torch

from ..errors import ConfigError
from .features import kernel_to_theta, num_features, quadratic_features
from .identifiability import Invariants, exact_invariants
from .lstsq import equilibrated_constraints, rank_cutoff
from .rollouts import Transitions

__all__ = ["RowBlock", "KeptRows", "OUTLIER_FACTOR", "WEIGHTED", "row_scales", "typical_row", "parse_reuse",
           "reuse_window", "check_reuse", "sweep_map", "REUSE_CHOICES"]

REUSE_CHOICES = "all, none, auto or window N (a positive integer N: the last N collections)"


def parse_reuse(value, where: str = "learner.reuse") -> str:
    """``learner.reuse`` normalized: ``"all"``, ``"none"``, ``"auto"`` or ``"window N"`` (an
    integer N >= 1 alone means the same)."""
    if isinstance(value, int) and not isinstance(value, bool):
        value = f"window {value}"
    if isinstance(value, str):
        text = " ".join(value.strip().lower().split())
        if text in ("all", "none", "auto"):
            return text
        match = re.fullmatch(r"window (\d+)", text)
        if match and int(match.group(1)) >= 1:
            return f"window {int(match.group(1))}"
    raise ConfigError(f"{where}: expected {REUSE_CHOICES}, got {value!r}")


def reuse_window(reuse: str) -> int | None:
    """Collections kept: None for all, 0 for none, N for ``window N`` (``reuse`` resolved)."""
    if reuse == "all":
        return None
    if reuse == "none":
        return 0
    return int(reuse.split()[1])


def check_reuse(reuse: str, beta: float, plain: bool, estimator: str = "lstsq", learner: str = "") -> str:
    """The resolved ``learner.reuse`` (``auto``: all for one-step value iteration by least
    squares, none otherwise), or a :class:`ConfigError` where keeping rows is not exact or not
    implemented. ``plain``: the learner is plain value iteration (the other rules, and the
    guard, solve their own way)."""
    reuse = parse_reuse(reuse)
    if reuse == "auto":
        return "all" if plain and beta == 0 and estimator == "lstsq" else "none"
    if reuse != "none" and not plain:
        what = f" ({learner})" if learner else ""
        raise ConfigError(f"learner.reuse: {reuse} keeps one-step rows of plain value iteration; this "
                          f"learner{what} solves its own way (policy iteration, hybrid, identify, the bursts "
                          "guard); use learner.reuse: none")
    if reuse != "none" and estimator != "lstsq":
        raise ConfigError(f"learner.reuse: {reuse} keeps rows for least squares; learner.estimator: "
                          f"{estimator} weighs each collection by its own instruments (not kept); use "
                          "learner.estimator: lstsq or learner.reuse: none")
    if reuse != "none" and beta > 0:
        raise ConfigError(f"learner.reuse: {reuse} needs one-step targets (learner.beta: 0): a multistep "
                          f"row (beta {beta:g}) holds N_j - 1 actions of its own iteration's policy, which "
                          "later iterations cannot re-target; set learner.beta: 0 or learner.reuse: none")
    return reuse


def _qr_r(A: torch.Tensor, keep: int) -> torch.Tensor:
    """The first ``keep`` rows of R of ``A (batch, rows, c)`` (zero rows where rows < keep).
    Zero rows pad every episode's block to a multiple of 64 bytes: LAPACK rounds differently on
    differently aligned blocks (as in :func:`.lstsq.solve_bellman_lstsq`), and an episode must
    give the same factor at any position of any batch."""
    batch, rows, c = A.shape
    pad = max(keep - rows, 0)
    pad += next(p for p in range(8) if (rows + pad + p) * c % 8 == 0)
    A = torch.cat([A, A.new_zeros(batch, pad, c)], 1)
    return torch.linalg.qr(A, mode="r")[1][:, :keep]


# Rows up to this many times the first collection's median size |z| keep weight 1; beyond, a row
# counts as one of that size (weight (OUTLIER_FACTOR ref / |z|)^2): a loop that ran away, not data.
OUTLIER_FACTOR = 10.0
# Off: every row weight 1, as before the weights (benchmarks/noise_reuse.py --unweighted, and the
# tests of the case the weights mend).
WEIGHTED = True


def row_scales(z: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """The square root of each Bellman row's weight ``(batch, rows)`` for ``z (batch, rows, l)``:
    1 up to :data:`OUTLIER_FACTOR` times ``ref (batch,)`` (the typical size of a row; 0: none yet)
    and ``OUTLIER_FACTOR ref / |z|`` beyond, so that a scaled row has that size. Formed without
    squaring, which would underflow to 0 for a row 1e154 times the bound."""
    size = _row_sizes(z)
    bound = OUTLIER_FACTOR * ref.to(size).unsqueeze(-1)
    scale = bound / size.clamp_min(torch.finfo(z.dtype).tiny)
    return torch.where((ref.to(size.device) > 0).unsqueeze(-1) & (size > bound), scale, torch.ones_like(size))


def _row_sizes(z: torch.Tensor) -> torch.Tensor:
    """|z| of each row ``(batch, rows)``, scaled by the row's largest entry first (a plain
    norm overflows beyond 1e154, where the scaled row is still representable)."""
    top = z.abs().amax(-1, keepdim=True)
    top = torch.where(top > 0, top, torch.ones_like(top))
    return top.squeeze(-1) * (z / top).norm(dim=-1)


def typical_row(z: torch.Tensor) -> torch.Tensor:
    """``(batch,)``: the median size |z| of the finite rows of ``z (batch, rows, l)`` (0 where
    none is finite)."""
    size = _row_sizes(z)
    ref = torch.where(torch.isfinite(size), size, torch.full_like(size, float("nan"))).nanmedian(-1).values
    return torch.where(torch.isfinite(ref), ref, torch.zeros_like(ref))


class RowBlock(NamedTuple):
    """The rows of some collections, compressed, per episode: ``R (batch, f, f + f_p + 1)`` the
    first f rows of the triangular factor of ``[Phi | Psi | U]``; ``Rz (batch, l, l)`` that of z;
    ``col_max (batch, f)`` and ``z_max (batch, l)`` the largest magnitudes (NaN carried);
    ``rows (batch,)`` how many rows."""

    R: torch.Tensor
    Rz: torch.Tensor
    col_max: torch.Tensor
    z_max: torch.Tensor
    rows: torch.Tensor

    @staticmethod
    def of(data: Transitions, mask: torch.Tensor | None = None, scales: torch.Tensor | None = None) -> "RowBlock":
        """One-step rows ``data`` (``mask (batch,)``: the episodes whose rows count; the others
        get an empty block); ``scales (batch, rows)``: each row weighted by its scale squared (z
        and zp[k+1] times the scale, the cost times it twice: the features are quadratic)."""
        z, zp_end, cost, l = data.z, data.zp_end, data.cost, data.z.shape[-1]
        if scales is not None:
            z, zp_end, cost = z * scales.unsqueeze(-1), zp_end * scales.unsqueeze(-1), cost * scales * scales
        f = num_features(l)
        A = torch.cat([quadratic_features(z), quadratic_features(zp_end), cost.unsqueeze(-1)], -1)
        rows = torch.full((z.shape[0],), z.shape[1], dtype=torch.long, device=z.device)
        if mask is not None:
            keep = mask.to(z.device)
            A = torch.where(keep.reshape(-1, 1, 1), A, torch.zeros_like(A))
            z = torch.where(keep.reshape(-1, 1, 1), z, torch.zeros_like(z))
            rows = torch.where(keep, rows, torch.zeros_like(rows))
        absmax = lambda t: torch.maximum(t.amax(1), -t.amin(1))       # noqa: E731  NaN carried
        return RowBlock(_qr_r(A, f), _qr_r(z, l), absmax(A[..., :f]), absmax(z), rows)

    @staticmethod
    def merge(blocks: list["RowBlock"]) -> "RowBlock":
        """One block holding the rows of all ``blocks``: QR of their stacked factors."""
        if len(blocks) == 1:
            return blocks[0]
        f, l = blocks[0].R.shape[1], blocks[0].Rz.shape[1]
        col_max, z_max = blocks[0].col_max, blocks[0].z_max
        for b in blocks[1:]:
            col_max, z_max = torch.maximum(col_max, b.col_max), torch.maximum(z_max, b.z_max)
        return RowBlock(_qr_r(torch.cat([b.R for b in blocks], 1), f), _qr_r(torch.cat([b.Rz for b in blocks], 1), l),
                        col_max, z_max, sum(b.rows for b in blocks))

    def empty_where(self, mask: torch.Tensor) -> "RowBlock":
        """This block with the episodes ``mask (batch,)`` emptied (their rows discarded)."""
        m = mask.to(self.R.device)
        return RowBlock(*(torch.where(m.reshape(-1, *([1] * (t.dim() - 1))), torch.zeros_like(t), t) for t in self))


class KeptRows:
    """The rows kept so far, per episode: all of them (``window`` None), or those of the last
    ``window`` collections. :meth:`add` the newest collection, solve on :attr:`rows`, then
    :meth:`commit`. ``weighted``: rows far beyond the typical size are weighted down
    (:func:`row_scales`), the typical size ``row_ref (batch,)`` being the median of an episode's
    first collection (kept while that collection leaves a window, so that a window of runaway
    collections cannot raise it; reset by :meth:`clear`)."""

    def __init__(self, window: int | None, discount: torch.Tensor, ninputs: int, weighted: bool = True):
        self.window, self.discount, self.ninputs, self.weighted = window, discount, ninputs, weighted
        self.row_ref = torch.zeros_like(discount)  # the first collection's typical row size (row_scales)
        self.blocks: list[RowBlock] = []
        self.rows: RowBlock | None = None       # all kept rows as one block
        self._invariants = None

    @classmethod
    def fixed(cls, data: Transitions, ninputs: int) -> "KeptRows":
        """The rows of a recorded log, factored once (every iteration sees the same rows)."""
        kept = cls(None, data.discount, ninputs, weighted=False)
        kept.add(data)
        kept.commit()
        return kept

    def add(self, data: Transitions, mask: torch.Tensor | None = None) -> None:
        """The newest collection's one-step rows (of the episodes ``mask (batch,)``)."""
        scales = None
        if self.weighted and WEIGHTED:
            have = torch.ones_like(self.row_ref, dtype=torch.bool) if mask is None else mask.to(self.row_ref.device)
            first = have & (self.row_ref == 0)
            self.row_ref = torch.where(first, typical_row(data.z).to(self.row_ref), self.row_ref)
            scales = row_scales(data.z, self.row_ref)
        self.blocks.append(RowBlock.of(data, mask, scales))
        if self.window is not None:
            self.blocks = self.blocks[-self.window:]
        self.rows = RowBlock.merge(self.blocks)
        self._invariants = None

    def commit(self) -> None:
        """End of an iteration: with every row kept, the blocks become one."""
        if self.window is None:
            self.blocks = [self.rows]

    def clear(self, mask: torch.Tensor) -> None:
        """Drop every kept row of the episodes ``mask (batch,)`` (a new plant: online relearning)."""
        self.blocks = [b.empty_where(mask) for b in self.blocks]
        self.row_ref = torch.where(mask.to(self.row_ref.device), torch.zeros_like(self.row_ref), self.row_ref)
        self.rows = RowBlock.merge(self.blocks) if self.blocks else None
        self._invariants = None

    def invariants(self, exo: torch.Tensor) -> Invariants:
        """The exact invariants of all kept rows (cached until rows change)."""
        if self._invariants is None:
            r = self.rows
            self._invariants = exact_invariants(r.Rz, exo, self.ninputs, rows=r.rows, scale=r.z_max)
        return self._invariants

    def system(self, H: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(R (batch, f, f), Q'Y (batch, f))``: the least squares on every kept row for the
        target of kernel ``H (batch, l, l)`` and gain ``K (batch, m, l - m)``, compressed (the
        same solution, singular values and residual up to a constant)."""
        f = self.rows.R.shape[1]
        R, P, c = self.rows.R[..., :f], self.rows.R[..., f:-1], self.rows.R[..., -1]
        return R, c + self.discount.unsqueeze(-1) * (P @ kernel_to_theta(target_kernel(H, K)).unsqueeze(-1))[..., 0]

    def state_dict(self) -> dict:
        return {"window": -1 if self.window is None else self.window,
                "blocks": [tuple(b) for b in self.blocks], "row_ref": self.row_ref.clone()}

    def load_state_dict(self, sd: dict) -> None:
        self.window = None if int(sd["window"]) < 0 else int(sd["window"])
        # a checkpoint from before the weights has no reference: the next collection sets it
        self.row_ref = sd.get("row_ref", torch.zeros_like(self.row_ref)).clone()
        self.blocks = [RowBlock(*b) for b in sd["blocks"]]
        self.rows = RowBlock.merge(self.blocks) if self.blocks else None
        self._invariants = None


def target_kernel(H: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """``G = [I; -K]' H [I; -K] (batch, l - m, l - m)``: ``zp' G zp = z' H z`` at the greedy
    action ``u = -K zp``."""
    m = K.shape[-2]
    Hpp, Hpu, Huu = H[:, :-m, :-m], H[:, :-m, -m:], H[:, -m:, -m:]
    HpuK = Hpu @ K
    return Hpp - HpuK - HpuK.transpose(-1, -2) + K.transpose(-1, -2) @ Huu @ K


def sweep_map(kept: KeptRows, constraints: torch.Tensor, rank_rtol: float | None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(X (batch, f, f), cond (batch,))``: theta = X Q'Y solves the kept rows' least squares
    (unscaled coordinates), from one SVD of the equilibrated factor with the invariants
    ``constraints (batch, f, e)``; ``rank_rtol``: as ``LearnerSettings.rank_rtol``."""
    R, rows = kept.rows.R[..., :kept.rows.R.shape[1]], kept.rows
    f = R.shape[-1]
    col_max = rows.col_max
    finite = torch.isfinite(col_max).all(-1) & torch.isfinite(R).flatten(1).all(-1)
    keep = finite.reshape(-1, 1, 1)
    col_scale = torch.where(finite.unsqueeze(-1) & (col_max > 0), col_max, torch.ones_like(col_max))
    M = torch.cat([R / col_scale.unsqueeze(1), equilibrated_constraints(constraints, col_scale)], 1)
    M = torch.where(keep, M, torch.zeros_like(M))
    U, s, Vh = torch.linalg.svd(M, full_matrices=False)
    cut = rank_cutoff(s, rows.rows + constraints.shape[-1], f, rank_rtol)
    kept_s = s > cut
    inv = torch.where(kept_s, 1.0 / s.clamp_min(torch.finfo(s.dtype).tiny), torch.zeros_like(s))
    X = (Vh.transpose(-1, -2) * inv.unsqueeze(-2)) @ U[:, :f].transpose(-1, -2) / col_scale.unsqueeze(-1)
    X = torch.where(keep, X, torch.full_like(X, float("nan")))
    low = torch.gather(s, -1, (kept_s.sum(-1) - 1).clamp_min(0).unsqueeze(-1))[..., 0]
    return X, s[..., 0] / low.clamp_min(torch.finfo(s.dtype).tiny)
