"""Value iteration's per-episode record: what each episode's last active iteration showed, and why
it stopped (:class:`EpisodeMonitor`, batch-first tensors, saved and resumed with the learner),
with the fault codes and the advice its statuses give."""

from __future__ import annotations

import math

import torch

from ..formatting import fmt_number
from .features import kernel_to_theta, theta_to_kernel
from .identifiability import (Invariants, describe_direction, difference_share, nonzero_columns, output_lags,
                              project_out)
from .lstsq import MAX_WEAK
from .status import Status, message

__all__ = ["EpisodeMonitor", "DIVERGED_ADVICE", "FIRST_DIVERGED_ADVICE", "MAX_DIRECTIONS",
           "NONE", "NON_FINITE", "DIVERGED", "NO_GAIN", "UNRESOLVED"]


# Fault codes: why an episode was frozen.
NONE, NON_FINITE, DIVERGED, NO_GAIN, UNRESOLVED = 0, 1, 2, 3, 4
MAX_DIRECTIONS = 3                     # undetermined directions spelled out per episode
# A weak direction limits K when rounding along it can move K by more than this, relative.
WEAK_K_TOL = 1e-6
# precision_limited (dtypes below float64): the working precision resolves K only to worse than
# this, relative (the accuracy an ok episode is expected to have; float64 resolves eps64 / eps
# times more from the same data).
RESOLUTION_LIMIT = 1e-4
# Fast sampling (issue 20): the direction the data lose, or excite least, is a difference of
# consecutive output samples: what :func:`.identifiability.difference_share` leaves off 1 is at
# most this over the window N (measured: 1.5e-9 and 1.8e-5 on the aircraft pitch's lost
# direction under lqt and servo, 2.2e-2 on the cart-pendulum's weakest at N 2, 1e-6 on the servo
# mass-spring-damper's). A relation with no difference in it leaves 1/N (y(k-1)^2), 2/N (a sum of
# samples) or 1/sqrt(N) (y(k-1) u(k)), so the bound scales with N; a lost direction for want of
# probing carries u(k) and sits far from it ...
SAMPLING_RESIDUE = 0.1
# ... while the probing is not negligible: at least this share of u(k) (the part the running gain
# did not choose). Measured (studies/physical_plants.py): 1.2e-2 and 8.9e-4 on those two, where
# 10-250x more probing left K 1e-3 to 1e-2 off and a 5-30x longer period reached 1e-7 to 1e-10;
# 1.4e-4 on the cart probed 10x less, where 10x the period reached 3e-10; 1.7e-6 on the thermal
# plant probed at 1e-8 of its reference, the same signature, but there the probing is missing.
PROBE_SHARE = 1e-4


_g = fmt_number                # ".3g", n/a where not finite


def _kept(j: int) -> str:
    return "the initial ones" if j <= 1 else f"those of iteration {j - 1}"


def _merge_basis(active: torch.Tensor, new: torch.Tensor, old: torch.Tensor | None) -> torch.Tensor:
    """The undetermined directions ``(batch, f, e)``: ``new`` for the ``active (batch,)``
    episodes, ``old`` for the rest, padded to a common width; columns zero in every episode
    are left out."""
    if old is None:
        old = torch.zeros(new.shape[0], new.shape[1], 0, dtype=new.dtype)
    width = max(new.shape[-1], old.shape[-1])
    pad = lambda t: torch.nn.functional.pad(t, (0, width - t.shape[-1]))  # noqa: E731
    merged = torch.where(active.reshape(-1, 1, 1), pad(new), pad(old))
    return nonzero_columns(merged)


def nan_where(mask: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """``values`` with NaN where ``mask`` (both ``(batch,)``)."""
    return torch.where(mask, torch.full_like(values, math.nan), values)


class EpisodeMonitor:
    """What each episode's last active iteration showed, and why it stopped.

    Args:
        batch: number of episodes. nfeatures: f = l(l+1)/2.
        signal_scale: ``(batch,)`` size of the measured signals at the start (max|zp| after the
            warm-up); the divergence bound is ``divergence_limit`` times it.
        labels: names of the entries of z (for describing undetermined directions).
        dtype: the working floating point type (its eps sets what counts as resolved).
        columns: the entries of z whose growth is measured (default all; the servo formulation:
            its errors, see :func:`torch_msql.system.servo.servo_problem`).
    """

    def __init__(self, batch: int, nfeatures: int, signal_scale: torch.Tensor,
                 divergence_limit: float, labels: list[str], dtype=torch.float64,
                 columns: torch.Tensor | None = None):
        self.nfeatures, self.labels, self.divergence_limit = nfeatures, labels, float(divergence_limit)
        self.columns = columns              # the entries of z whose size is measured (None: all)
        self.dtype_name = str(dtype).replace("torch.", "")
        self.eps = torch.finfo(dtype).eps
        tiny = torch.finfo(torch.float64).tiny
        self.scale = signal_scale.detach().cpu().double().clamp_min(tiny)
        nan = torch.full((batch,), math.nan, dtype=torch.float64)
        self.fault = torch.zeros(batch, dtype=torch.long)
        self.iteration = torch.zeros(batch, dtype=torch.long)       # last active iteration
        self.rank = torch.full((batch,), -1, dtype=torch.long)
        self.cond = nan.clone()                                      # of the determined part
        # bounds on it where the solve only bracketed it (learning.lstsq.CondBracket; NaN: cond
        # is exact). Value iteration finds it exactly at every record that ends an episode; an
        # episode held since an earlier record (its later updates backed off) keeps the bounds.
        self.cond_lo, self.cond_hi = nan.clone(), nan.clone()
        self.dH = nan.clone()                                        # on the determined part
        self.Hmax = nan.clone()
        self.dK = nan.clone()
        self.Kmax = nan.clone()
        self.growth = torch.zeros(batch, dtype=torch.float64)       # max|z| / scale, so far
        self.invariants = torch.zeros(batch, dtype=torch.long)      # exact invariants
        self.undetermined = torch.zeros(batch, dtype=torch.long)    # lost rank beyond them
        self.gain_determined = torch.ones(batch, dtype=torch.bool)
        self.reference_only = torch.zeros(batch, dtype=torch.bool)  # K lacks only w(k-N) parts
        self.weak_limit = torch.zeros(batch, dtype=torch.float64)   # K error rounding may leave
        self.tol = nan.clone()                                       # of the stopping rule
        self.gain_res = nan.clone()                                  # K's resolution, relative
        self.probe_share = nan.clone()                               # the probing's share of u(k)
        # The directions to spell out, kept as vectors and described only when read (the text
        # costs a millisecond a direction; a sweep of high-order plants has hundreds a step):
        # up to MAX_DIRECTIONS undetermined ones and the weak ones with their relative sizes.
        self.dir_vecs = torch.zeros(batch, nfeatures, MAX_DIRECTIONS, dtype=torch.float64)
        self.dir_count = torch.zeros(batch, dtype=torch.long)
        self.weak_vecs = torch.zeros(batch, nfeatures, MAX_WEAK, dtype=torch.float64)
        self.weak_sizes = torch.full((batch, MAX_WEAK), math.nan, dtype=torch.float64)
        self._texts: dict[int, tuple[list[str], list[str]]] = {}   # from a checkpoint of old
        self.basis: torch.Tensor | None = None      # (batch, f, e) undetermined directions

    # -- per iteration --------------------------------------------------------------------------
    def size(self, z: torch.Tensor) -> torch.Tensor:
        """``(batch,)`` max|z| of ``z (batch, rows, l)`` over the initial size (NaN counts as 0,
        Inf stays)."""
        z = z if self.columns is None else z[..., self.columns.to(z.device)]
        size = z.detach().abs().flatten(1).cpu().double()
        return torch.where(torch.isnan(size), torch.zeros_like(size), size).amax(-1) / self.scale

    def grown(self, z: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """``(batch,)`` True where an active episode's data ``z (batch, rows, l)`` exceed the
        divergence bound (Inf counts as beyond it; NaN is left to the finiteness check)."""
        ratio = self.size(z)
        act = active.cpu()
        self.growth = torch.where(act, torch.maximum(self.growth, ratio), self.growth)
        return (act & (ratio > self.divergence_limit)).to(z.device)

    def record(self, iteration: int, active, res, invariants, undetermined, dH, Hmax, dK, Kmax,
               grown, finite_data, finite_H, finite_K, weak_limit=None, tol=None, resolution=None,
               unresolved=None, probe_share=None) -> None:
        """Store the numbers of this iteration for the episodes that were active in it.

        ``res``: the :class:`~.lstsq.LstsqResult`; ``invariants``: the
        :class:`~.identifiability.Invariants`; ``undetermined (batch, f, e)``: invariants and lost
        rank together; ``dH``, ``dK``: changes on the determined part; ``weak_limit (batch,)``:
        relative K error that rounding along the weak directions may leave; ``tol (batch,)``: the
        tolerance the stopping rule used; ``resolution (batch,)``: relative accuracy to which the
        working precision resolves K; ``probe_share (batch,)``: the share of the rows' u(k) that the
        running gain did not choose (the probing; None where unknown, a log)."""
        act = active.cpu()
        cpu = lambda t: t.detach().cpu()  # noqa: E731
        l = len(self.labels)
        i, k = torch.triu_indices(l, l)
        on_gain = torch.tensor([lab.endswith("(k)") for lab in self.labels])[k]
        on_ref = on_gain & torch.tensor([lab.startswith("w") for lab in self.labels])[i]
        null = res.null
        lost = cpu(null.count) if null is not None else torch.zeros_like(self.undetermined)
        gain_det = cpu(null.gain_determined) if null is not None else torch.ones_like(self.gain_determined)
        if invariants is None:          # a learner without Bellman features (identify)
            invariants = Invariants(torch.zeros(act.shape[0], self.nfeatures, 0), torch.zeros_like(self.invariants),
                                    torch.zeros_like(self.invariants), torch.zeros_like(self.invariants))
        self.invariants = torch.where(act, cpu(invariants.count), self.invariants)
        self.undetermined = torch.where(act, lost, self.undetermined)
        self.gain_determined = torch.where(act, gain_det, self.gain_determined)
        if null is not None:
            nb = cpu(null.basis).double()
            beyond_ref = nb[:, on_gain & ~on_ref, :].norm(dim=1).amax(-1) > 1e-6
            self.reference_only = torch.where(act, ~beyond_ref & (lost > 0), self.reference_only)
        self.basis = _merge_basis(act, cpu(undetermined).double(), self.basis)
        inv_basis = cpu(invariants.basis).double()
        weak = None if res.weak is None else cpu(res.weak).double()
        weak_size = None if res.weak_size is None else cpu(res.weak_size).double()
        # the lost directions that reach K first (stable: ties by index), then the invariants
        cands, keys = [inv_basis], [torch.where(inv_basis.abs().sum(1) > 0, 1.0, math.inf).double()]
        if null is not None:
            gain_norm = nb[:, on_gain, :].norm(dim=1)
            keys.insert(0, torch.where((nb.abs().sum(1) > 0) & (lost > 0).unsqueeze(-1), -gain_norm, math.inf))
            cands.insert(0, nb)
        cands, keys = torch.cat(cands, -1), torch.cat(keys, -1).double()
        if cands.shape[-1] < MAX_DIRECTIONS:
            pad = MAX_DIRECTIONS - cands.shape[-1]
            cands = torch.cat([cands, torch.zeros(*cands.shape[:2], pad, dtype=cands.dtype)], -1)
            keys = torch.cat([keys, torch.full((keys.shape[0], pad), math.inf, dtype=keys.dtype)], -1)
        order = torch.sort(keys, dim=-1, stable=True).indices[:, :MAX_DIRECTIONS]
        vecs = torch.gather(cands, 2, order.unsqueeze(1).expand(-1, cands.shape[1], -1))
        count = torch.isfinite(keys).sum(-1).clamp_max(MAX_DIRECTIONS)
        sizes = torch.full_like(self.weak_sizes, math.nan) if weak_size is None else weak_size
        wvecs = torch.zeros_like(self.weak_vecs) if weak is None else weak
        self.dir_vecs = torch.where(act.reshape(-1, 1, 1), vecs.double(), self.dir_vecs)
        self.dir_count = torch.where(act, count, self.dir_count)
        self.weak_vecs = torch.where(act.reshape(-1, 1, 1), wvecs, self.weak_vecs)
        self.weak_sizes = torch.where(act.unsqueeze(-1), sizes, self.weak_sizes)
        for b in torch.nonzero(act).flatten().tolist():
            self._texts.pop(b, None)
        if resolution is not None:
            self.gain_res = torch.where(act, cpu(resolution).double(), self.gain_res)
        if tol is not None:
            self.tol = torch.where(act, cpu(tol).double(), self.tol)
        if probe_share is not None:
            self.probe_share = torch.where(act, cpu(probe_share).double(), self.probe_share)
        if weak_limit is not None:
            self.weak_limit = torch.where(act, cpu(weak_limit).double(), self.weak_limit)
        self.iteration = torch.where(act, torch.full_like(self.iteration, iteration), self.iteration)
        self.rank = torch.where(act, cpu(res.rank).long(), self.rank)
        self.cond = torch.where(act, cpu(res.cond).double(), self.cond)
        br = res.bracket
        lo, hi = (nan_where(cpu(br.exact), cpu(t).double()) for t in (br.lo, br.hi)) if br is not None \
            else (torch.full_like(self.cond, math.nan),) * 2
        self.cond_lo = torch.where(act, lo, self.cond_lo)
        self.cond_hi = torch.where(act, hi, self.cond_hi)
        for name, value in (("dH", dH), ("Hmax", Hmax), ("dK", dK), ("Kmax", Kmax)):
            setattr(self, name, torch.where(act, cpu(value).double(), getattr(self, name)))
        grown, fd, fH, fK = (cpu(t) for t in (grown, finite_data, finite_H, finite_K))
        fault = torch.full_like(self.fault, NONE)
        fault[~fK] = torch.where(self.gain_determined, NON_FINITE, NO_GAIN)[~fK]   # Huu singular
        fault[~fd | ~fH] = NON_FINITE
        fault[grown] = DIVERGED
        if unresolved is not None:
            fault[cpu(unresolved) & fd & fH] = UNRESOLVED
        self.fault = torch.where(act & (self.fault == NONE), fault, self.fault)

    # -- reading --------------------------------------------------------------------------------
    @property
    def directions(self) -> list[list[str]]:
        """Per episode: its undetermined directions of the last active iteration, as relations."""
        return [self._texts[b][0] if b in self._texts else
                [describe_direction(self.dir_vecs[b, :, c], self.labels) for c in range(int(self.dir_count[b]))]
                for b in range(self.dir_count.shape[0])]

    @property
    def weak(self) -> list[list[str]]:
        """Per episode: its weakly excited directions of the last active iteration."""
        return [self._texts[b][1] if b in self._texts else
                [f"{describe_direction(self.weak_vecs[b, :, c], self.labels)} (excitation "
                 f"{_g(float(self.weak_sizes[b, c]))} s_max)"
                 for c in range(self.weak_sizes.shape[-1]) if math.isfinite(float(self.weak_sizes[b, c]))]
                for b in range(self.dir_count.shape[0])]

    def sampling_limited(self, lost: bool) -> torch.Tensor:
        """``(batch,)`` bool: the data are limited by fast sampling, not by the probing: the
        first lost direction (``lost``) or the weakest one is a difference of consecutive
        output samples (:data:`SAMPLING_RESIDUE`) and the probing is at least
        :data:`PROBE_SHARE` of u(k). More probing or rows hardly separate samples that the
        plant does not move apart; a longer sampling period does."""
        if lost:
            vec, seen = self.dir_vecs[..., 0], (self.undetermined > 0) & (self.dir_count > 0)
        else:
            vec, seen = self.weak_vecs[..., 0], torch.isfinite(self.weak_sizes[:, 0])
        share = difference_share(vec, self.labels)
        lags = output_lags(self.labels)
        window = max((len(c) for c in lags), default=1)
        probed = torch.nan_to_num(self.probe_share, nan=0.0) >= PROBE_SHARE
        return seen & probed & (1.0 - share <= SAMPLING_RESIDUE / window)

    def resolution(self) -> torch.Tensor:
        """``(batch,)`` the relative accuracy to which the working precision resolves K (eps cond
        where the learner does not say)."""
        return torch.where(torch.isfinite(self.gain_res), self.gain_res, self.eps * self.cond)

    def flags(self, converged: torch.Tensor, cond_limit: float) -> dict:
        """What the record shows per episode: status -> ``(batch,)`` bool (non_finite, diverged,
        rank_deficient, precision_limited, ill_conditioned, not_converged), for the learner to
        resolve with its own."""
        conv = converged.cpu()
        short = (self.resolution() > RESOLUTION_LIMIT) & (self.eps > torch.finfo(torch.float64).eps)
        return {
            Status.NON_FINITE: self.fault == NON_FINITE,
            Status.DIVERGED: self.fault == DIVERGED,
            Status.RANK_DEFICIENT: (self.fault == NO_GAIN) | ~self.gain_determined,
            Status.PRECISION_LIMITED: short | (self.fault == UNRESOLVED),
            Status.ILL_CONDITIONED: self.cond > cond_limit,
            Status.NOT_CONVERGED: ~conv,
        }

    def details(self, statuses: list[Status], *, tol: float, cond_limit: float,
                max_iterations: int, noise: bool = False) -> list[dict]:
        """Per episode: the message of its status (``statuses``: the learner's, one per episode)
        and the numbers behind them (JSON-ready). ``tol``: the tolerance the stopping rule used;
        ``noise``: the data carry measurement noise or a process disturbance (only then is it
        named as a cause). The learner writes the messages of its own statuses."""
        out = []
        directions, weak_texts = self.directions, self.weak
        fast_lost, fast_weak = self.sampling_limited(lost=True), self.sampling_limited(lost=False)
        for b, status in enumerate(statuses):
            j = int(self.iteration[b])
            rank, f = int(self.rank[b]), self.nfeatures
            cond, dH, Hmax, dK, Kmax, growth = (float(t[b]) for t in (
                self.cond, self.dH, self.Hmax, self.dK, self.Kmax, self.growth))
            n_inv, n_lost = int(self.invariants[b]), int(self.undetermined[b])
            dirs, weak = directions[b], weak_texts[b]
            n_und = n_inv + n_lost
            und = (f"; H is undetermined along {n_und} direction(s) that leave the policy unchanged on "
                   f"every window the data can show ({n_inv} exact invariant(s) of the data, minimum-norm "
                   f"solution): {'; '.join(dirs)}") if n_und and status != Status.RANK_DEFICIENT else ""
            limit = float(self.weak_limit[b])
            tol_b = float(self.tol[b]) if math.isfinite(float(self.tol[b])) else tol
            weak_note = (f"; weakly excited: {weak[0]}, which may leave K off by about {_g(limit)} "
                         "relative: raise learner.exploration.scale (or learner.samples)"
                         ) if weak and limit > WEAK_K_TOL else ""
            rule = (f"max|dH| {_g(dH)} on the determined part of H vs tol max|H| {_g(tol_b * Hmax)} "
                    f"(tol {_g(tol_b)}), max|dK| {_g(dK)}")
            fields = dict(iteration=j, detail="", advice="")
            if status == Status.OK:
                if dH > tol_b * Hmax:   # stopped on the rest of H (the learner's reference_block)
                    rule = (f"all of H but its reference block settled to learner.tol {tol:g}, max|dK| "
                            f"{_g(dK)}; the reference block (the value of the reference alone, which no "
                            f"input moves) still moved by {_g(dH)} and was set to the fixed point of its "
                            "own recursion")
                fields["detail"] = rule + und + weak_note
            elif status == Status.NOT_CONVERGED:
                causes = [f"the iteration limit learner.max_iterations {max_iterations} was reached "
                          f"before the stopping rule (learner.tol {tol:g}, or eps cond where larger) fired"]
                if noise:
                    causes.append("measurement noise keeps dH from reaching tol")
                fields.update(detail="last " + rule,
                              advice="; ".join(causes) + ": raise learner.max_iterations or learner.tol"
                              + und + weak_note)
            elif status == Status.RANK_DEFICIENT and bool(fast_lost[b]):
                fields.update(detail=f"the data determine only {rank} of {f} directions of H and the "
                              f"missing ones reach K; undetermined: {dirs[0]}, a difference of consecutive "
                              "output samples",
                              advice="The " + self.sampling_advice(b))
            elif status == Status.RANK_DEFICIENT and bool(self.reference_only[b]):
                fields.update(detail=f"the data determine only {rank} of {f} directions of H; the "
                              "missing ones reach K only through the reference state w, which stays in a "
                              "subspace (zero amplitude or frequency?)",
                              advice="That part of K is not determined and does not act on this "
                              "reference (min-norm solution)")
            elif status == Status.RANK_DEFICIENT:
                fields.update(detail=f"the data determine only {rank} of {f} directions of H and the "
                              "missing ones reach K" + (f"; undetermined: {dirs[0]}" if dirs else ""),
                              advice="Excite the plant (raise learner.exploration.scale, or a signal other "
                              "than none)")
            elif status == Status.PRECISION_LIMITED:
                res = float(self.resolution()[b])
                fields.update(dtype=self.dtype_name,
                              detail=f"with condition number {_g(cond)} of the scaled features and the "
                              f"probing's share of the targets, {self.dtype_name} (eps {self.eps:.2g}) "
                              f"resolves K only to about {_g(res)} relative (last max|dH| {_g(dH)}); the "
                              f"same data in float64 would resolve about "
                              f"{_g(res * torch.finfo(torch.float64).eps / self.eps)}",
                              advice=("H and K are " + _kept(j) + ". " if int(self.fault[b]) == UNRESOLVED
                                      else "") + "Use dtype: float64")
            elif status == Status.ILL_CONDITIONED and bool(fast_weak[b]):
                fields.update(cond=_g(cond), cond_limit=f"{cond_limit:g}",
                              advice=f"the weakest direction, {weak[0]}, is a difference of consecutive "
                              "output samples; the " + self.sampling_advice(b) + und)
            elif status == Status.ILL_CONDITIONED:
                fields.update(cond=_g(cond), cond_limit=f"{cond_limit:g}",
                              advice="raise the probing scale or learner.samples" + und)
            elif status == Status.DIVERGED:
                fields.update(detail=f"the measured signals grew to {_g(growth)} times their initial size "
                              f"(bound learner.divergence_limit {self.divergence_limit:g})",
                              advice=f"The policy K^{j - 1} destabilizes the plant; H and K are {_kept(j)}. "
                              + (FIRST_DIVERGED_ADVICE if j <= 1 else DIVERGED_ADVICE))
            else:
                fields.update(detail="the data or the solution", advice=f"H and K are {_kept(j)}")
            if self.eps > torch.finfo(torch.float64).eps and status != Status.OK \
                    and status != Status.PRECISION_LIMITED:
                fields["advice"] += (f"; {self.dtype_name} resolves K here only to about "
                                     f"{_g(float(self.resolution()[b]))} relative: rerun in dtype: float64 to "
                                     f"tell whether {self.dtype_name} is the cause")
            out.append({
                "status": status, "message": message(status, **fields), "iteration": j, "rank": rank,
                "features": f, "cond": cond if math.isfinite(cond) else None,
                "last_dH": dH if math.isfinite(dH) else None,
                "last_dK": dK if math.isfinite(dK) else None,
                "growth": growth if math.isfinite(growth) else None,
                "invariants": n_inv, "undetermined": n_und, "undetermined_directions": dirs,
                "weak_directions": weak,
            })
            lo, hi = float(self.cond_lo[b]), float(self.cond_hi[b])
            if math.isfinite(lo) and math.isfinite(hi):       # cond is the bracket's estimate
                out[-1]["cond_bounds"] = [lo, hi]
        return out

    def sampling_advice(self, b: int) -> str:
        """What episode ``b`` should change where :meth:`sampling_limited`: a coarser sampling."""
        return (f"plant moves little between samples (sampled fast against its dynamics), and more probing "
                f"(now {_g(float(self.probe_share[b]))} of u(k)) or more rows separate them only slowly: "
                "sample coarser, with a longer sampling period plant.T (5 to 30 times)")

    def determined_error(self, H: torch.Tensor, H_star: torch.Tensor) -> torch.Tensor:
        """max|H - H*| per episode ``(batch,)`` after removing the undetermined directions of the
        last iteration from the difference (equal to max|H - H*| where all are determined)."""
        diff = (H - H_star).detach().cpu().double()
        if self.basis is not None:
            theta = project_out(kernel_to_theta(diff), self.basis)
            diff = theta_to_kernel(theta, diff.shape[-1])
        return diff.abs().flatten(1).amax(-1)

    # -- persistence ----------------------------------------------------------------------------
    _TENSORS = ("scale", "fault", "iteration", "rank", "cond", "dH", "Hmax", "dK", "Kmax", "growth",
                "invariants", "undetermined", "gain_determined", "reference_only", "weak_limit", "tol",
                "gain_res", "dir_vecs", "dir_count", "weak_vecs", "weak_sizes", "probe_share", "cond_lo", "cond_hi")

    def state_dict(self) -> dict:
        sd = {k: getattr(self, k).clone() for k in self._TENSORS}
        if self._texts:
            sd["texts"] = {b: [list(d), list(w)] for b, (d, w) in self._texts.items()}
        sd["basis"] = None if self.basis is None else self.basis.clone()
        return sd

    def load_state_dict(self, sd: dict) -> None:
        for k in self._TENSORS:
            if k in sd:
                setattr(self, k, sd[k].clone())
        self._texts = {int(b): (list(d), list(w)) for b, (d, w) in sd.get("texts", {}).items()}
        self.basis = None if sd.get("basis") is None else sd["basis"].clone()


# What works when value iteration's own iterates destabilize the plant (issue 9; measured in
# tests/learning/test_nonminimum_phase.py: on a stable non-minimum-phase plant the hybrid method,
# policy iteration from K^0 = 0 and beta 4 reach K* where beta 0 and 1 diverge; an initial
# kernel fixed the SPEC's plant but not that one, so it comes last).
DIVERGED_ADVICE = ("Use learner.method: hybrid, or policy iteration (learner.method: policy_iteration) from a "
                   "known stabilizing learner.initial_gain (zero where the plant is open-loop stable); a "
                   "larger learner.beta or a larger initial kernel (learner.initial_kernel, e.g. 10) helps on "
                   "some plants")


# Iteration 1 runs the initial gain on a behaviour trajectory as long as learner.samples: an
# open-loop unstable plant under K^0 = 0 grows over it before value iteration has done anything.
FIRST_DIVERGED_ADVICE = ("The initial gain K^0 (learner.initial_gain, zero by default) does not keep the "
                         "plant within the bound over the first behaviour trajectory: give a stabilizing "
                         "learner.initial_gain, or collect the first iteration's rows from shorter restarted "
                         "behaviour trajectories")
