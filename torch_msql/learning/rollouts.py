"""Data collection for the Bellman equations: windows of N_j steps of closed-loop data.

Every collector returns :class:`Transitions`, the pieces of eq. 28 that do not depend on the
Q-kernel being evaluated: ``z[k] = [zp[k]; u[k]]``, the discounted cost of the next N_j steps,
and ``zp[k + N_j]``. A learner adds its own target on top (value iteration: the greedy action
of the current gain at ``zp[k + N_j]``; policy iteration: the same with the unknown kernel).
Only u, y and w enter these tensors: the plant state x stays inside the simulator. Every step
here is a measured one (``noisy=True``: measurement noise and process disturbance, if any).

Three probing schedules:
  * ``window_start`` (bias-free): a behaviour trajectory runs the current policy plus probing;
    every row is a short rollout of its own, branching off the behaviour after its (probed)
    action at step k and following the current policy without probing for N_j - 1 more steps.
    The behaviour is cut into short pieces restarted from x0 (``segment`` rows each), so that
    no row comes from a long run of a destabilizing gain (open-loop unstable plants, K = 0);
  * ``every_step`` (the paper's protocol): one trajectory, probing at every step, rows at
    consecutive steps. The actions inside each window are not the policy's, which biases the
    multistep target (SPEC section 6);
  * ``bursts`` (one physical trajectory that cannot be reset, bias-free): per row, ``lead``
    probed steps (default N: they excite ubar and ybar), the probed first action (the row's
    z[k]), then N_j - 1 steps of the policy alone; lead + N_j steps a row. With lead = N the
    state x[k-N] is excited only by what is left of earlier probing, which a fast closed loop
    erases within the clean steps (rank loss); lead = 2N excites it too. Its guard is
    :mod:`torch_msql.guard`.

A black-box plant (:mod:`..system.protocol`) runs one trajectory per episode: ``every_step`` and
``bursts`` run on it as they are; ``window_start`` needs its ``save``/``restore`` and runs each
row's branch on the plant itself, one row after another (:func:`_branch_rows`).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ..system.fused import FusedLoop, flatten_state, fusable, unflatten_state
from ..system.problem import LoopState, TrackingProblem, applied_input, stack_states
from ..system.protocol import is_black_box
from ..system.reconstruction import Window
from .probing import Probing

__all__ = ["Transitions", "SCHEDULES", "warm_up", "restart", "run_behaviour", "collect"]

SCHEDULES = ("window_start", "every_step", "bursts")


class Transitions(NamedTuple):
    """``z (batch, rows, l)``, ``cost (batch, rows)`` = sum_{i<N_j} gamma^i U[k+i],
    ``zp_end (batch, rows, nzp)`` = zp[k + N_j], ``discount (batch,)`` = gamma^N_j,
    ``steps``: plant steps simulated per episode to collect them."""

    z: torch.Tensor
    cost: torch.Tensor
    zp_end: torch.Tensor
    discount: torch.Tensor
    steps: int


class Trajectory(NamedTuple):
    """``zp (batch, T, nzp)`` before each action, ``u (batch, T, m)``, ``U (batch, T)``,
    ``after``: the states after each step, stacked ``(batch, T, ...)`` (None unless asked)."""

    zp: torch.Tensor
    u: torch.Tensor
    U: torch.Tensor
    after: LoopState | None


def warm_up(problem: TrackingProblem, state: LoopState, k: int, probing: Probing,
            steps: int | None = None):
    """``steps`` (None: N) probed steps from an empty window; after N the window is a true
    history."""
    for _ in range(problem.window if steps is None else steps):
        state, _, _ = problem.step(state, probing(k), noisy=True)
        k += 1
    return state, k


def restart(problem: TrackingProblem, state: LoopState, k: int, probing: Probing, keep_w: bool,
            steps: int | None = None):
    """x back to x0 (and w back to w0 unless ``keep_w``), then :func:`warm_up` of ``steps``."""
    fresh = problem.initial_state()
    if keep_w:
        fresh = fresh._replace(w=state.w)
    return warm_up(problem, fresh, k, probing, steps)


def run_behaviour(problem: TrackingProblem, state: LoopState, k: int, K: torch.Tensor,
                  probing: Probing, steps: int, record_states: bool = False):
    """``steps`` steps of ``u = -K zp + probing``. Returns (Trajectory, final state, k); its ``u``
    is the input applied (:func:`~..system.problem.applied_input`: a saturating plant's, not the
    command), the one the plant is linear in."""
    zps, us, Us, after = [], [], [], []
    for _ in range(steps):
        zp = problem.zp(state)
        u = problem.policy(K, state) + probing(k)
        state, U, _ = problem.step(state, u, noisy=True)
        zps.append(zp), us.append(applied_input(state)), Us.append(U)
        if record_states:
            after.append(state)
        k += 1
    traj = Trajectory(torch.stack(zps, 1), torch.stack(us, 1), torch.stack(Us, 1),
                      stack_states(after) if record_states else None)
    return traj, state, k


def _discounts(gamma: torch.Tensor, horizon: int) -> torch.Tensor:
    """``(batch, horizon)``: gamma^0 ... gamma^(horizon-1)."""
    powers = torch.arange(horizon, dtype=gamma.dtype, device=gamma.device)
    return gamma.unsqueeze(-1) ** powers


def default_segment(problem: TrackingProblem) -> int:
    """Rows per behaviour trajectory by default: l, the length of z. An open-loop unstable plant
    under K = 0 then grows by about radius^(N + l) before the next restart (order 8, radius 1.15:
    about 1e2, instead of 1e14 over one trajectory of all its rows), and so does a destabilizing
    intermediate gain: with 2 l, one of four seeded order-8 plants diverged at iteration 5 after
    a gain of closed-loop radius 1.47 (tests/learning/test_unstable_plants.py)."""
    return problem.nz


def _segmented_behaviour(problem, state, k, K, probing, rows: int, segment: int | None):
    """The behaviour of ``rows`` steps in ceil(rows / segment) pieces of near-equal length, each
    after the first restarted from x0 (w runs on) with N + 1 probed steps: the extra step
    excites x[k-N] of the piece's first row, which would otherwise be x0 again in every piece
    (ybar = W_N x0 + D_N ubar, the same linear relation repeated). Returns (Trajectory with the
    states after each step, final state, k, number of restarts)."""
    lengths = _segment_lengths(rows, segment)
    count = len(lengths)
    pieces = []
    for i, length in enumerate(lengths):
        if i > 0:
            state, k = restart(problem, state, k, probing, keep_w=True, steps=problem.window + 1)
        traj, state, k = run_behaviour(problem, state, k, K, probing, length, record_states=True)
        pieces.append(traj)
    if count == 1:
        return pieces[0], state, k, 0
    cat = lambda tensors: torch.cat(list(tensors), 1)  # noqa: E731  (along time)
    after = LoopState(cat(p.after.x for p in pieces), cat(p.after.w for p in pieces),
                      Window(*(cat(getattr(p.after.window, f) for p in pieces) for f in Window._fields)))
    traj = Trajectory(cat(p.zp for p in pieces), cat(p.u for p in pieces), cat(p.U for p in pieces), after)
    return traj, state, k, count - 1


def _segment_lengths(rows: int, segment: int | None) -> list[int]:
    count = 1 if segment is None else -(-rows // segment)
    return [rows // count + (i < rows % count) for i in range(count)]


def _branch_rows(problem, state, k, K, probing, rows: int, horizon: int, segment: int | None):
    """``window_start`` on a black-box plant: the same rows as the batched branches, one at a
    time. After each behaviour step the plant is saved, the row's N_j - 1 policy steps run on it,
    and it is restored for the behaviour to go on. Returns (z, cost, zp_end, state, k, steps)."""
    plant, gamma = problem.plant, problem.gamma
    if not plant.branchable:
        raise ValueError("window_start on a black-box plant needs its save() and restore(); use "
                         "bursts or every_step")
    zs, costs, ends, steps = [], [], [], 0
    for i, length in enumerate(_segment_lengths(rows, segment)):
        if i > 0:
            state, k = restart(problem, state, k, probing, keep_w=True, steps=problem.window + 1)
            steps += problem.window + 1
        for _ in range(length):
            head, state, k = run_behaviour(problem, state, k, K, probing, 1)
            saved, branch, cost = plant.save(), state, head.U[:, 0]
            for j in range(1, horizon):
                branch, U, _ = problem.step(branch, problem.policy(K, branch), noisy=True)
                cost = cost + gamma ** j * U
            plant.restore(saved)
            zs.append(torch.cat([head.zp[:, 0], head.u[:, 0]], -1))
            costs.append(cost), ends.append(problem.zp(branch))
            steps += horizon
    return torch.stack(zs, 1), torch.stack(costs, 1), torch.stack(ends, 1), state, k, steps


# Up to this many episodes the fused simulator collects window_start data: on the CPU its
# batched products of padded D x D maps (D = n + N(m + p + q) + q) beat the step's small
# structured ones only while the per-matrix overhead is small against the Python work it saves
# (inverter, collect alone, the behaviour's pieces side by side: 3.8x faster at 64 episodes,
# 1.9x at 256, even at 512, 0.9x at 1,024; benchmarks/bench_scaling.py --fused). The pieces side
# by side through the general step did not pay at 4,096 (102 ms against 82 ms one after another,
# measured once). The two paths agree to rounding, not bit for bit, so shards on either side of
# the bound differ at that level.
FUSED_MAX_BATCH = 256


def _fusable(problem: TrackingProblem) -> bool:
    """The fused simulator applies (a linear plant, no step hooks, no noise on the data: its
    draws follow the steps one by one) and pays (at most :data:`FUSED_MAX_BATCH` episodes)."""
    noise = problem.noise
    return fusable(problem) and (noise is None or not noise.enabled) and problem.batch <= FUSED_MAX_BATCH


def _fused_window_start(problem, state, k, K, probing, rows: int, horizon: int, segment: int | None):
    """:func:`collect`'s ``window_start`` by :class:`FusedLoop` (one product per step for the
    behaviour and for all branch rollouts), the behaviour's pieces side by side: they
    share nothing but w, which runs on through every step regardless and so is known at each
    piece's start. Pieces 1, 2, ... restart from x0 with their N + 1 probed warm-up steps (the
    general step) while piece 0 goes on from ``state``; then every piece takes its behaviour
    steps at once, each with the probing of its own step indices, so a step of Python serves all
    pieces (the same rows as one piece after another, to rounding).
    Returns (z, cost, zp_end, final state, k, number of restarts)."""
    loop = FusedLoop(problem, K)
    lengths = _segment_lengths(rows, segment)
    count, longest = len(lengths), lengths[0]          # lengths are near-equal, longest first
    lead = problem.window + 1 if count > 1 else 0
    first, end = [], k                                 # k of each piece's first behaviour step
    for i, length in enumerate(lengths):
        end += lead if i > 0 else 0
        first.append(end)
        end += length
    steps = torch.tensor(first).unsqueeze(-1) - lead + torch.arange(lead + longest)   # (count, lead + longest)
    steps[0, :lead] = k                            # piece 0 has no warm-up: those draws go unused
    v = _probing_at(probing, steps)                                        # (batch, count, T, m)
    s = loop.pad(flatten_state(state).unsqueeze(1))                        # (batch, 1, P)
    if count > 1:
        # w at each restart: stepped on from the behaviour's w, as the pieces would have left it
        offsets = [f - lead - k for f in first[1:]]
        w, starts = state.w, []
        for d in range(offsets[-1] + 1):
            if d in offsets:
                starts.append(w)
            w = problem.exo(w)
        fresh = problem.initial_state()
        rest = LoopState(fresh.x.unsqueeze(1).expand(-1, count - 1, -1), torch.stack(starts, 1),
                         problem.recon.empty(problem.batch, count - 1, dtype=fresh.x.dtype, device=fresh.x.device))
        for t in range(lead):
            rest, _, _ = problem.step(rest, v[:, 1:, t], noisy=True)
        s = torch.cat([s, loop.pad(flatten_state(rest))], 1)               # (batch, count, P)
    zps, us, Us, after = [], [], [], []
    for b in range(longest):
        s, u, U, zp = loop.step(s, v[:, :, lead + b])
        zps.append(zp), us.append(u), Us.append(U), after.append(s)
    # piece-major rows; a piece one row shorter than the longest drops its last step
    keep = torch.tensor([i * longest + b for i, length in enumerate(lengths) for b in range(length)],
                        device=s.device)
    rows_of = lambda parts: torch.stack(parts, 2).flatten(1, 2).index_select(1, keep)  # noqa: E731
    branch, cost = rows_of(after), rows_of(Us)                             # (batch, rows, P)
    state = unflatten_state(problem, loop.unpad(after[lengths[-1] - 1][:, -1]))
    gamma = problem.gamma.unsqueeze(-1)
    for i in range(1, horizon):                    # all rows of all episodes at once
        branch, _, U, _ = loop.step(branch)
        cost = cost + gamma ** i * U
    z = torch.cat([rows_of(zps), rows_of(us)], -1)
    return z, cost, loop.zp(branch), state, end, count - 1


def _probing_at(probing, steps: torch.Tensor) -> torch.Tensor:
    """The probing at the step indices ``steps (*S)``: ``(batch, *S, m)``, by one draw where it is a
    :class:`Probing`, else step by step (a caller's own callable, or one that wraps a Probing to
    pick or record its draws: learning/active.py, system/trace.py)."""
    if type(probing) is Probing:
        return probing.grid(steps)
    draws = [probing(k) for k in steps.flatten().tolist()]
    return torch.stack(draws, 1).reshape(draws[0].shape[0], *steps.shape, draws[0].shape[-1])


def collect(schedule: str, problem: TrackingProblem, state: LoopState, k: int, K: torch.Tensor,
            probing: Probing, rows: int, horizon: int, lead: int | None = None,
            segment: int | None = None):
    """Collect ``rows`` Bellman rows of ``horizon`` (= N_j) steps under gain ``K (batch, m, nzp)``.

    ``lead`` (bursts only): probed steps before each row's first action; None: N.
    ``segment`` (window_start only): rows per behaviour trajectory; the behaviour restarts from
    x0 (a fresh window of N probed steps, w running on) every ``segment`` rows, so that no row
    comes from a long run of a destabilizing gain. None: one trajectory.

    Returns (Transitions, the behaviour's final state, its step index k).
    """
    gamma = problem.gamma
    if schedule == "every_step":
        traj, state, k = run_behaviour(problem, state, k, K, probing, rows + horizon - 1)
        zps = torch.cat([traj.zp, problem.zp(state).unsqueeze(1)], 1)         # (batch, T+1, nzp)
        windows = traj.U.unfold(1, horizon, 1)                               # (batch, rows, horizon)
        cost = (windows * _discounts(gamma, horizon).unsqueeze(1)).sum(-1)
        z = torch.cat([zps[:, :rows], traj.u[:, :rows]], -1)
        zp_end = zps[:, horizon:horizon + rows]
        steps = rows + horizon - 1
    elif schedule == "window_start" and is_black_box(problem.plant):
        z, cost, zp_end, state, k, steps = _branch_rows(problem, state, k, K, probing, rows, horizon, segment)
    elif schedule == "window_start" and _fusable(problem):
        z, cost, zp_end, state, k, restarts = _fused_window_start(problem, state, k, K, probing, rows, horizon,
                                                                  segment)
        steps = rows + rows * (horizon - 1) + restarts * (problem.window + 1)
    elif schedule == "window_start":
        traj, state, k, restarts = _segmented_behaviour(problem, state, k, K, probing, rows, segment)
        branch, cost = traj.after, traj.U.clone()
        for i in range(1, horizon):                    # all rows of all episodes at once
            branch, U, _ = problem.step(branch, problem.policy(K, branch), noisy=True)
            cost = cost + gamma.unsqueeze(-1) ** i * U
        z = torch.cat([traj.zp, traj.u], -1)
        zp_end = problem.zp(branch)
        steps = rows + rows * (horizon - 1) + restarts * (problem.window + 1)
    elif schedule == "bursts":
        zs, costs, ends = [], [], []
        lead = problem.window if lead is None else lead
        for _ in range(rows):
            _, state, k = run_behaviour(problem, state, k, K, probing, lead)
            head, state, k = run_behaviour(problem, state, k, K, probing, 1)
            cost = head.U[:, 0]
            for i in range(1, horizon):
                state, U, _ = problem.step(state, problem.policy(K, state), noisy=True)
                cost, k = cost + gamma ** i * U, k + 1
            zs.append(torch.cat([head.zp[:, 0], head.u[:, 0]], -1))
            costs.append(cost), ends.append(problem.zp(state))
        z, cost, zp_end = torch.stack(zs, 1), torch.stack(costs, 1), torch.stack(ends, 1)
        steps = rows * (lead + horizon)
    else:
        raise ValueError(f"unknown probing schedule {schedule!r}; choose one of {SCHEDULES}")
    return Transitions(z, cost, zp_end, gamma ** horizon, steps), state, k
