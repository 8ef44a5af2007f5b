"""Recording the physical trajectory of a run, for the figures (time plots of y, r, e, u, probing).

:class:`Trace` hooks onto a :class:`TrackingProblem`'s step (``with Trace(problem) as trace:``) and keeps
every step of the trajectory the plant runs, whatever drives it (a learner's behaviour, the
bursts schedule, a noise-free continuation). Side rollouts over extra dimensions (the
``window_start`` branches, which a real plant cannot run) are not recorded. Probing draws are
recorded by wrapping the :class:`Probing` (:meth:`Trace.tap`), keyed by the step index k.
"""

from __future__ import annotations

import contextlib

import torch

from .problem import TrackingProblem

__all__ = ["Trace"]


class _Tap:
    """A Probing that remembers what it returned at each step index."""

    def __init__(self, probing, store: dict):
        self._inner, self._store = probing, store

    def __call__(self, k: int) -> torch.Tensor:
        value = self._inner(k)
        self._store[k] = value.detach().clone()
        return value

    def __getattr__(self, name):
        return getattr(self._inner, name)


class Trace:
    """Per step of the physical trajectory: ``y``, ``r``, ``e`` ``(batch, p)``, ``u (batch, m)``."""

    def __init__(self, *problems: TrackingProblem):
        self.problems = problems
        self.y, self.r, self.e, self.u = [], [], [], []
        self.probes: dict[int, torch.Tensor] = {}
        self._hooks = contextlib.ExitStack()

    def tap(self, probing):
        """``probing`` wrapped so that its draws are recorded (by step index)."""
        return _Tap(probing, self.probes)

    def _recorder(self, problem: TrackingProblem):
        """The step hook that records ``problem``'s trajectory steps."""
        def record(state, u, noisy, step):
            out = step(state, u, noisy)
            if state.x.dim() == 2:                       # the trajectory itself, not a branch
                self.y.append(out[0].window.ybar[:, 0].detach().clone())   # what was measured
                self.r.append(problem.exo.reference(state.w).detach().clone())
                self.e.append(out[2].detach().clone())
                self.u.append(u.detach().clone())
            return out
        return record

    def __enter__(self) -> "Trace":
        for problem in self.problems:
            self._hooks.enter_context(problem.step_hook(self._recorder(problem)))
        return self

    def __exit__(self, *exc) -> None:
        self._hooks.close()

    def __len__(self) -> int:
        return len(self.y)

    def arrays(self) -> dict[str, torch.Tensor]:
        """``y, r, e (batch, T, p)``, ``u (batch, T, m)``, ``probe (batch, T, m)`` (zero where the
        step was not probed)."""
        out = {k: torch.stack(v, 1) for k, v in (("y", self.y), ("r", self.r), ("e", self.e),
                                                 ("u", self.u))}
        probe = torch.zeros_like(out["u"])
        for k, v in self.probes.items():
            if 0 <= k < probe.shape[1]:
                probe[:, k] = v
        out["probe"] = probe
        return out
