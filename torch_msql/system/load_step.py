"""The load step: the plant changes at a given sample of the trajectory, and nothing says so.

:class:`LoadStep` hooks onto the step of the problem the controller knows (``before``): from
trajectory step ``at`` on, the plant of ``after`` runs instead (the state x carries over). It
counts the steps of the trajectory itself (``x (batch, n)``), so whatever drives the plant (a
learner's behaviour, the guard, a running policy) sees the change at the same sample, and the
other step hooks (the trace, the guard) see the steps of ``after``'s plant too; side
rollouts over extra dimensions are left to ``before``. Both problems share the reference, the
cost and the window.
"""

from __future__ import annotations

import contextlib

from .problem import TrackingProblem

__all__ = ["LoadStep"]


class LoadStep:
    """``with LoadStep(before, after, at):`` ``before.step`` runs ``after``'s plant from trajectory
    step ``at`` on; :attr:`count` is the number of trajectory steps so far."""

    def __init__(self, before: TrackingProblem, after: TrackingProblem, at: int):
        self.before, self.after, self.at, self.count = before, after, at, 0
        self._hook = contextlib.ExitStack()

    def _switch(self, state, u, noisy, step):
        if state.x.dim() == 2:
            switched = self.count >= self.at
            self.count += 1
            if switched:
                return self.after.step(state, u, noisy)
        return step(state, u, noisy)

    def __enter__(self) -> "LoadStep":
        self._hook.enter_context(self.before.step_hook(self._switch, innermost=True))
        return self

    def __exit__(self, *exc) -> None:
        self._hook.close()
