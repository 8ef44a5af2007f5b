"""One hook list on TrackingProblem.step: the trace, the load step and the guard stack in any order."""

import pytest
import torch

import torch_msql as tm
from torch_msql.system.load_step import LoadStep
from torch_msql.system.trace import Trace

DT = torch.float64


def _problems():
    ref = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4)
    before = tm.TrackingProblem(tm.LinearPlant.ups_inverter(Ro=50.0), ref, 0.1, 1e-3, 0.009, 2)
    after = tm.TrackingProblem(tm.LinearPlant.ups_inverter(Ro=40.0), ref, 0.1, 1e-3, 0.009, 2)
    return before, after


def _drive(problem, steps):
    """``steps`` steps of u = 1; returns the states x[1..steps] (batch, steps, n)."""
    state, xs = problem.initial_state(), []
    u = torch.ones(problem.batch, 1, dtype=DT)
    for _ in range(steps):
        state, _, _ = problem.step(state, u)
        xs.append(state.x)
    return torch.stack(xs, 1)


def _expected(before, after, at, steps):
    """The same trajectory from the plant matrices directly (no TrackingProblem.step)."""
    x, xs = before.x0.clone(), []
    u = torch.ones(before.batch, 1, dtype=DT)
    for k in range(steps):
        x = (before.plant if k < at else after.plant)(x, u)
        xs.append(x)
    return torch.stack(xs, 1)


@pytest.mark.parametrize("trace_first", [True, False])
def test_trace_and_load_step_nest_in_either_order(trace_first):
    before, after = _problems()
    trace, world = Trace(before), LoadStep(before, after, 3)
    outer, inner = (trace, world) if trace_first else (world, trace)
    with outer, inner:
        xs = _drive(before, 6)
    torch.testing.assert_close(xs, _expected(before, after, 3, 6), rtol=0, atol=0)
    assert len(trace) == 6                                   # every step recorded, both plants
    xs_measured = [before.x0, *_expected(before, after, 3, 5).unbind(1)]   # y[k] = C x[k], k < 6
    y = torch.stack([before.plant.output(x) for x in xs_measured], 1)
    torch.testing.assert_close(trace.arrays()["y"], y, rtol=0, atol=0)
    assert before.step_hooks == [] and "step" not in vars(before)
    torch.testing.assert_close(_drive(before, 6), _expected(before, before, 6, 6), rtol=0, atol=0)


def test_hooks_leave_in_any_order_and_see_the_controllers_u_outermost_last():
    before, _ = _problems()
    seen = []

    def scale(factor):
        def hook(state, u, noisy, step):
            seen.append(factor)
            return step(state, factor * u, noisy)
        return hook

    first, second = scale(2.0), scale(3.0)
    a, b = before.step_hook(first), before.step_hook(second)
    a.__enter__()
    b.__enter__()
    state = before.initial_state()
    u = torch.ones(1, 1, dtype=DT)
    hooked = before.step(state, u)[0].x
    a.__exit__(None, None, None)                             # the first one leaves first
    assert before.step_hooks == [second]
    b.__exit__(None, None, None)
    assert seen == [3.0, 2.0] and before.step_hooks == []   # the last added ran first
    torch.testing.assert_close(hooked, before.step(state, 6.0 * u)[0].x, rtol=0, atol=0)
