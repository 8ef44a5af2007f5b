"""Active-only work: episodes that have finished leave the batch for data collection and the least
squares, while every result stays per episode.

In a sweep many episodes converge iterations before the last one does; without this, each of
them still simulates its rows and solves its least squares every iteration, only to be masked
out. :class:`ActiveSubset` narrows a value-iteration learner to its active episodes for the
collect-and-solve of one iteration and widens what it produced back to the whole batch. The
random draws are keyed per episode (:mod:`torch_msql.system.draws`), so the probing and the
noise draw for the active episodes alone and still give them exactly the numbers they would
have seen among all of them (tests/learning/test_active.py).

Used only where it cannot change a result: the plant is a :class:`LinearPlant` with no step
hooks (nothing observes the trajectory), and the behaviour restarts from x0 every iteration
(``window_start`` with ``restart``), so a finished episode's behaviour state, which stops
moving, is never used again.
"""

from __future__ import annotations

import torch

from ..system.fused import subproblem
from ..system.problem import LoopState
from ..system.reconstruction import Window
from .identifiability import Invariants, NullSpace
from .lstsq import CondBracket, LstsqResult
from .probing import Probing

__all__ = ["ENABLED", "ActiveSubset", "scatter_result"]

# False: every episode rides along every iteration (the reference the tests compare with).
ENABLED = True


class _SubsetProbing:
    """A probing without :meth:`~.probing.Probing.select` (a caller's own): it draws for the whole
    batch and returns rows ``idx``."""

    def __init__(self, inner, idx: torch.Tensor):
        self._inner, self._idx = inner, idx

    def __call__(self, k: int) -> torch.Tensor:
        draw = self._inner(k)
        return draw[self._idx.to(draw.device)]

    def __getattr__(self, name):
        return getattr(self._inner, name)


def _index_state(state: LoopState, idx: torch.Tensor) -> LoopState:
    return LoopState(state.x[idx], state.w[idx], Window(*(t[idx] for t in state.window)))


def _scatter(full: torch.Tensor, idx: torch.Tensor, part: torch.Tensor) -> torch.Tensor:
    out = full.clone()
    out[idx] = part
    return out


def _widen(part: torch.Tensor, idx: torch.Tensor, batch: int, fill) -> torch.Tensor:
    """``part (len(idx), ...)`` as ``(batch, ...)`` with ``fill`` in the other rows."""
    out = torch.full((batch, *part.shape[1:]), fill, dtype=part.dtype, device=part.device)
    out[idx] = part
    return out


def scatter_result(res: LstsqResult, idx: torch.Tensor, batch: int, rank: torch.Tensor,
                   cond: torch.Tensor) -> LstsqResult:
    """An :class:`LstsqResult` of the episodes ``idx`` widened to ``batch``: the others get a zero
    solution, no lost or weak directions, and the ``rank``, ``cond (batch,)`` given (their last)."""
    null = None
    if res.null is not None:
        null = NullSpace(_widen(res.null.basis, idx, batch, 0.0), _widen(res.null.count, idx, batch, 0),
                         _widen(res.null.gain_determined, idx, batch, True))
    optional = lambda t, fill: None if t is None else _widen(t, idx, batch, fill)  # noqa: E731
    cond = _scatter(cond.to(res.cond.device, res.cond.dtype), idx, res.cond)
    bracket = None
    if res.bracket is not None:       # the others' cond is their last, as it stands (exact or not)
        br = res.bracket
        bracket = CondBracket(_scatter(cond, idx, br.lo), _scatter(cond, idx, br.hi),
                              _widen(br.exact, idx, batch, True), br.A, _widen(br.rows, idx, batch, -1))
    return LstsqResult(_widen(res.theta, idx, batch, 0.0),
                       _scatter(rank.to(res.rank.device, res.rank.dtype), idx, res.rank), cond,
                       _widen(res.finite, idx, batch, True), null, optional(res.weak, 0.0),
                       optional(res.weak_size, float("nan")), optional(res.scaled, 0.0), bracket)


class ActiveSubset:
    """``with ActiveSubset(learner, idx):`` the learner's problem, H, K, probing, exosystem
    invariants and behaviour state are those of the episodes ``idx`` (long, ascending); on exit
    the whole batch's are back, with the behaviour state and the last solve's ``invariants`` and
    ``null`` of those episodes written into them."""

    def __init__(self, learner, idx: torch.Tensor):
        self.learner, self.idx = learner, idx

    def __enter__(self) -> "ActiveSubset":
        L, idx = self.learner, self.idx
        self.saved = {k: getattr(L, k) for k in ("problem", "H", "K", "probing", "exo_invariants", "state")}
        sub = subproblem(L.problem, idx)
        if L.problem.noise is not None:
            sub.noise = L.problem.noise.subset(idx)       # keyed draws: the active episodes' alone
        L.problem, L.H, L.K = sub, L.H[idx], L.K[idx]
        L.probing = L.probing.select(idx) if isinstance(L.probing, Probing) else _SubsetProbing(L.probing, idx)
        L.exo_invariants = L.exo_invariants[idx]
        L.state = _index_state(L.state, idx)
        return self

    def __exit__(self, *exc) -> None:
        L, idx = self.learner, self.idx
        state, inv, null = L.state, L.invariants, L.null
        for k, v in self.saved.items():
            setattr(L, k, v)
        batch = L.problem.batch
        if exc[0] is not None:
            return
        full = self.saved["state"]
        L.state = LoopState(_scatter(full.x, idx, state.x), _scatter(full.w, idx, state.w),
                            Window(*(_scatter(f, idx, s) for f, s in zip(full.window, state.window))))
        if inv is not None:
            L.invariants = Invariants(_widen(inv.basis, idx, batch, 0.0),
                                      *(_widen(t, idx, batch, 0) for t in (inv.count, inv.linear, inv.exo)))
        if null is not None:
            L.null = NullSpace(_widen(null.basis, idx, batch, 0.0), _widen(null.count, idx, batch, 0),
                               _widen(null.gain_determined, idx, batch, True))
