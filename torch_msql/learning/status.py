"""Per-episode status of a learner, with the numbers behind it and a one-line message.

    ok              converged (H may still be undetermined along directions that do not reach K)
    not_converged   max|H^(j+1) - H^j| never fell below tol max|H| within max_iterations
    rank_deficient  the data do not determine K (no or too little excitation)
    ill_conditioned the determined part of the features is worse conditioned than cond_limit
    diverged        the behaviour signals outgrew divergence_limit times their initial size
                    (an intermediate policy destabilizes the plant), or the learned gain does
                    not stabilize the noise-free evaluation rollout
    non_finite      NaN or Inf in the data or the solution

An episode that diverges or turns non-finite is frozen with the H and K of its last good
iteration; the others in the batch go on. :class:`EpisodeMonitor` keeps the per-episode record
(batch-first tensors, so it is saved and resumed with the learner).
"""

from __future__ import annotations

import math

import torch

from ..formatting import fmt_number
from .features import kernel_to_theta, theta_to_kernel
from .identifiability import NullSpace, describe_direction, project_out

__all__ = ["STATUSES", "EpisodeMonitor", "flag_unstable_evaluation", "status_ladder"]

STATUSES = ("ok", "not_converged", "rank_deficient", "ill_conditioned", "diverged", "non_finite")

# Fault codes: why an episode was frozen.
NONE, NON_FINITE, DIVERGED, NO_GAIN = 0, 1, 2, 3
MAX_DIRECTIONS = 3                     # undetermined directions spelled out per episode


def status_ladder(converged, failed, rank_short, diverged=None) -> list[str]:
    """The status of learners without an :class:`EpisodeMonitor` (critic, BPTT), from ``(batch,)``
    flags, the most severe first: diverged, non_finite, rank_deficient (unless converged),
    not_converged, ok."""
    out = []
    for b in range(len(converged)):
        if diverged is not None and diverged[b]:
            out.append("diverged")
        elif failed[b]:
            out.append("non_finite")
        elif rank_short[b] and not converged[b]:
            out.append("rank_deficient")
        else:
            out.append("ok" if converged[b] else "not_converged")
    return out


_g = fmt_number                # ".3g", n/a where not finite


def _kept(j: int) -> str:
    return "the initial ones" if j <= 1 else f"those of iteration {j - 1}"


class EpisodeMonitor:
    """What each episode's last active iteration showed, and why it stopped.

    Args:
        batch: number of episodes. nfeatures: f = l(l+1)/2.
        signal_scale: ``(batch,)`` size of the measured signals at the start (max|zp| after the
            warm-up); the divergence bound is ``divergence_limit`` times it.
        labels: names of the entries of z (for describing undetermined directions).
    """

    def __init__(self, batch: int, nfeatures: int, signal_scale: torch.Tensor,
                 divergence_limit: float, labels: list[str]):
        self.nfeatures, self.labels, self.divergence_limit = nfeatures, labels, float(divergence_limit)
        tiny = torch.finfo(torch.float64).tiny
        self.scale = signal_scale.detach().cpu().double().clamp_min(tiny)
        nan = torch.full((batch,), math.nan, dtype=torch.float64)
        self.fault = torch.zeros(batch, dtype=torch.long)
        self.iteration = torch.zeros(batch, dtype=torch.long)       # last active iteration
        self.rank = torch.full((batch,), -1, dtype=torch.long)
        self.cond = nan.clone()                                      # of the determined part
        self.dH = nan.clone()
        self.Hmax = nan.clone()
        self.growth = torch.zeros(batch, dtype=torch.float64)       # max|z| / scale, so far
        self.undetermined = torch.zeros(batch, dtype=torch.long)
        self.gain_determined = torch.ones(batch, dtype=torch.bool)
        self.reference_only = torch.zeros(batch, dtype=torch.bool)  # K lacks only w(k-N) parts
        self.directions: list[list[str]] = [[] for _ in range(batch)]
        self.basis: torch.Tensor | None = None      # (batch, f, f) null directions, once any

    # -- per iteration --------------------------------------------------------------------------
    def grown(self, z: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """``(batch,)`` True where an active episode's data ``z (batch, rows, l)`` exceed the
        divergence bound (Inf counts as beyond it; NaN is left to the finiteness check)."""
        size = z.detach().abs().flatten(1).cpu().double()
        size = torch.where(torch.isnan(size), torch.zeros_like(size), size).amax(-1)
        ratio = size / self.scale
        act = active.cpu()
        self.growth = torch.where(act, torch.maximum(self.growth, ratio), self.growth)
        return (act & (ratio > self.divergence_limit)).to(z.device)

    def record(self, iteration: int, active, res, null: NullSpace | None, dH, Hmax, grown,
               finite_data, finite_H, finite_K) -> None:
        """Store the numbers of this iteration for the episodes that were active in it."""
        act = active.cpu()
        cpu = lambda t: t.detach().cpu()  # noqa: E731
        cond = cpu(res.cond).double()
        if null is not None:
            deficient = cpu(res.rank) < self.nfeatures
            cond = torch.where(deficient, cpu(null.cond).double(), cond)
            self.undetermined = torch.where(act, cpu(null.count), self.undetermined)
            self.gain_determined = torch.where(act, cpu(null.gain_determined), self.gain_determined)
            basis = cpu(null.basis).double()
            if self.basis is None:
                self.basis = torch.zeros(act.shape[0], self.nfeatures, self.nfeatures, dtype=torch.float64)
            self.basis = torch.where(act.reshape(-1, 1, 1), basis, self.basis)
            l = len(self.labels)
            i, k = torch.triu_indices(l, l)
            on_gain = torch.tensor([lab.endswith("(k)") for lab in self.labels])[k]
            on_ref = on_gain & torch.tensor([lab.startswith("w") for lab in self.labels])[i]
            beyond_ref = basis[:, on_gain & ~on_ref, :].norm(dim=1).amax(-1) > 1e-6
            self.reference_only = torch.where(act, ~beyond_ref & (cpu(null.count) > 0), self.reference_only)
            for b in torch.nonzero(act & (cpu(null.count) > 0)).flatten().tolist():
                cols = [basis[b, :, c] for c in range(basis.shape[-1]) if basis[b, :, c].abs().sum() > 0]
                cols.sort(key=lambda v: -float(v[on_gain].norm()))   # those that reach K first
                self.directions[b] = [describe_direction(v, self.labels) for v in cols[:MAX_DIRECTIONS]]
        else:
            self.undetermined = torch.where(act, torch.zeros_like(self.undetermined), self.undetermined)
            self.gain_determined = torch.where(act, torch.ones_like(self.gain_determined),
                                               self.gain_determined)
            for b in torch.nonzero(act).flatten().tolist():
                self.directions[b] = []
            if self.basis is not None:
                self.basis = torch.where(act.reshape(-1, 1, 1), torch.zeros_like(self.basis), self.basis)
        self.iteration = torch.where(act, torch.full_like(self.iteration, iteration), self.iteration)
        self.rank = torch.where(act, cpu(res.rank).long(), self.rank)
        self.cond = torch.where(act, cond, self.cond)
        self.dH = torch.where(act, cpu(dH).double(), self.dH)
        self.Hmax = torch.where(act, cpu(Hmax).double(), self.Hmax)
        grown, fd, fH, fK = (cpu(t) for t in (grown, finite_data, finite_H, finite_K))
        fault = torch.full_like(self.fault, NONE)
        fault[~fK] = torch.where(self.gain_determined, NON_FINITE, NO_GAIN)[~fK]   # Huu singular
        fault[~fd | ~fH] = NON_FINITE
        fault[grown] = DIVERGED
        self.fault = torch.where(act & (self.fault == NONE), fault, self.fault)

    # -- reading --------------------------------------------------------------------------------
    def status(self, converged: torch.Tensor, cond_limit: float) -> list[str]:
        out = []
        conv = converged.cpu()
        for b in range(self.fault.shape[0]):
            fault = int(self.fault[b])
            if fault == NON_FINITE:
                out.append("non_finite")
            elif fault == DIVERGED:
                out.append("diverged")
            elif fault == NO_GAIN or not bool(self.gain_determined[b]):
                out.append("rank_deficient")
            elif float(self.cond[b]) > cond_limit:
                out.append("ill_conditioned")
            elif not bool(conv[b]):
                out.append("not_converged")
            else:
                out.append("ok")
        return out

    def details(self, converged: torch.Tensor, *, tol: float, cond_limit: float,
                max_iterations: int) -> list[dict]:
        """Per episode: status, message and the numbers behind them (JSON-ready)."""
        out = []
        for b, status in enumerate(self.status(converged, cond_limit)):
            j = int(self.iteration[b])
            rank, f = int(self.rank[b]), self.nfeatures
            cond, dH, Hmax, growth = (float(t[b]) for t in (self.cond, self.dH, self.Hmax, self.growth))
            n_und = int(self.undetermined[b])
            dirs = self.directions[b]
            und = (f"; H is undetermined along {n_und} direction(s) that do not reach K "
                   f"(min-norm solution): {'; '.join(dirs)}") if n_und and status != "rank_deficient" else ""
            if status == "ok":
                msg = f"converged at iteration {j} (max|dH| {_g(dH)} <= tol max|H| {_g(tol * Hmax)})" + und
            elif status == "not_converged":
                msg = (f"not converged in {j} iterations: last max|dH| {_g(dH)} > tol max|H| "
                       f"{_g(tol * Hmax)}; raise learner.max_iterations (now {max_iterations}) or "
                       "learner.tol (measurement noise keeps dH from reaching tol)" + und)
            elif status == "rank_deficient" and bool(self.reference_only[b]):
                msg = (f"the data determine only {rank} of {f} directions of H at iteration {j}; the "
                       "missing ones reach K only through the reference state w, which stays in a "
                       "subspace (zero amplitude or frequency?): that part of K is not determined "
                       "and does not act on this reference (min-norm solution)")
            elif status == "rank_deficient":
                msg = (f"the data determine only {rank} of {f} directions of H at iteration {j} and "
                       "the missing ones reach K: excite the plant (raise "
                       "learner.exploration.scale, or a signal other than none)")
                if dirs:
                    msg += f"; undetermined: {dirs[0]}"
            elif status == "ill_conditioned":
                msg = (f"condition number {_g(cond)} of the scaled features exceeds learner.cond_limit "
                       f"{cond_limit:g} at iteration {j}; H and K may be inaccurate: raise the probing "
                       "scale or learner.samples")
            elif status == "diverged":
                msg = (f"the measured signals grew to {_g(growth)} times their initial size (bound "
                       f"learner.divergence_limit {self.divergence_limit:g}) in iteration {j}: the "
                       f"policy K^{j - 1} destabilizes the plant; H and K are {_kept(j)}. Use "
                       "exploration.schedule window_start, a smaller learner.beta or "
                       "learner.samples, or a stabilizing learner.initial_gain")
            else:
                msg = f"NaN or Inf in the data or the solution in iteration {j}; H and K are {_kept(j)}"
            out.append({
                "status": status, "message": msg, "iteration": j, "rank": rank, "features": f,
                "cond": cond if math.isfinite(cond) else None,
                "last_dH": dH if math.isfinite(dH) else None,
                "growth": growth if math.isfinite(growth) else None,
                "undetermined": n_und, "undetermined_directions": dirs,
            })
        return out

    def determined_error(self, H: torch.Tensor, H_star: torch.Tensor) -> torch.Tensor:
        """max|H - H*| per episode ``(batch,)`` after removing the undetermined directions of the
        last iteration from the difference (equal to max|H - H*| where all are determined)."""
        diff = (H - H_star).detach().cpu().double()
        if self.basis is not None:
            theta = project_out(kernel_to_theta(diff), self.basis)
            diff = theta_to_kernel(theta, diff.shape[-1])
        return diff.abs().flatten(1).amax(-1)

    # -- persistence ----------------------------------------------------------------------------
    _TENSORS = ("scale", "fault", "iteration", "rank", "cond", "dH", "Hmax", "growth",
                "undetermined", "gain_determined", "reference_only")

    def state_dict(self) -> dict:
        sd = {k: getattr(self, k).clone() for k in self._TENSORS}
        sd["directions"] = [list(d) for d in self.directions]
        sd["basis"] = None if self.basis is None else self.basis.clone()
        return sd

    def load_state_dict(self, sd: dict) -> None:
        for k in self._TENSORS:
            if k in sd:
                setattr(self, k, sd[k].clone())
        self.directions = [list(d) for d in sd["directions"]]
        self.basis = None if sd.get("basis") is None else sd["basis"].clone()


def flag_unstable_evaluation(details: list[dict], tracking_rms: list, limit: float) -> list[dict]:
    """An ``ok`` episode whose learned gain blows up the noise-free evaluation (tracking RMS not
    finite or above ``limit``) becomes ``diverged``: NaN is never reported as ok."""
    for d, rms in zip(details, tracking_rms):
        if rms is None or not math.isfinite(rms) or rms > limit:
            note = (f"the learned K does not stabilize the noise-free evaluation rollout "
                    f"(tracking RMS {_g(rms)})")
            if d["status"] == "ok":
                d["status"], d["message"] = "diverged", note
            else:
                d["message"] += "; " + note
    return details
