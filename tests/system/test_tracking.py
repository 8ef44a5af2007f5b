"""The steady-state tracking ratio: its closed form (the Sylvester steady-state map and the window's
Gramian on the reference alone) against the samples of the whole loop, on random plants of both
formulations, and an episode's ratio alone against the same episode in a batch."""

from __future__ import annotations

import pytest
import torch

import torch_msql as tm
from torch_msql.system import tracking
from torch_msql.system.servo import servo_problem

DT = torch.float64


def _plants(batch: int, n: int, m: int, p: int, seed: int) -> tm.LinearPlant:
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(batch, n, n, generator=g, dtype=DT)
    A = 0.9 * A / torch.linalg.eigvals(A).abs().amax(-1).reshape(-1, 1, 1)
    B = torch.randn(batch, n, m, generator=g, dtype=DT)
    return tm.LinearPlant(A, B, torch.randn(batch, p, n, generator=g, dtype=DT))


def _reference(p: int) -> tm.Exosystem:
    ref = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-3)
    return ref if p == 1 else tm.Exosystem(ref.F, ref.w0, torch.eye(2, dtype=DT)[:p])


CASES = [(form, n, m, p) for form in ("lqt", "servo") for n, m, p in ((2, 1, 1), (4, 1, 1), (3, 2, 2))]


def _problem(form: str, n: int, m: int, p: int):
    plant, ref = _plants(6, n, m, p, seed=n + m), _reference(p)
    if form == "lqt":
        return tm.TrackingProblem(plant, ref, 1.0, 0.1, 0.5, -(-n // p))
    # the error system has n + 2p states (the sinusoid's minimal polynomial per output)
    return servo_problem(plant, ref, 1.0, 0.1, 0.9, -(-(n + 2 * p) // p))


def _sampled(problem, K):
    """The ratio with every episode on the sampled path (the steady-state map refused)."""
    real = tracking._steady_error_map
    tracking._steady_error_map = lambda G, Ee, q: (real(G, Ee, q)[0], torch.zeros(G.shape[0], dtype=torch.bool))
    try:
        return tracking.tracking_ratio(problem, K)
    finally:
        tracking._steady_error_map = real


@pytest.mark.parametrize("case", CASES, ids=[f"{f}-n{n}-m{m}" for f, n, m, _ in CASES])
def test_closed_form_equals_the_samples_of_the_whole_loop(case):
    """K* and 0.6 K*: the two paths sum the same window. The samples keep what is left of the
    transient (TRANSIENT = 1e-12 of the start, in e relative to the ratio's scale about as much)
    and both add 1e4-1e5 rounded terms (about 1e-16 each), so they agree to 1e-12 of the ratio,
    not to the last bit (measured: 2.5e-14 relative under lqt). Under servo the internal model
    leaves rounding (1e-15 closed form, 1e-13 sampled): the absolute 1e-12. A loop that does not
    settle is Inf in both."""
    problem = _problem(*case)
    K = problem.ground_truth().K
    for gain in (K, 0.6 * K):
        closed, sampled = tracking.tracking_ratio(problem, gain), _sampled(problem, gain)
        assert torch.equal(torch.isinf(closed), torch.isinf(sampled))
        fin = torch.isfinite(closed)
        assert bool(fin.any())
        gap = (closed[fin] - sampled[fin]).abs()
        assert bool((gap <= 1e-12 * closed[fin] + 1e-12).all()), (case, gap.max())


def test_an_episode_alone_has_the_ratio_it_has_in_a_batch():
    """Bit for bit (shards of a sweep must equal the whole sweep): episode 4 of six, and alone."""
    plant, ref = _plants(6, 3, 1, 1, seed=7), _reference(1)
    whole = tm.TrackingProblem(plant, ref, 1.0, 0.1, 0.5, 3)
    alone = tm.TrackingProblem(tm.LinearPlant(plant.A[4:5], plant.B[4:5], plant.C[4:5]), ref, 1.0, 0.1, 0.5, 3)
    K = whole.ground_truth().K
    assert torch.equal(tracking.tracking_ratio(whole, K)[4:5], tracking.tracking_ratio(alone, K[4:5]))


def test_a_reference_without_states_has_nothing_to_track():
    """q = 0: the closed form would solve an empty Sylvester equation; the ratio is 0 (e dies with
    the transient), Inf where the loop does not settle."""
    plant = tm.LinearPlant.ups_inverter()
    none = tm.Exosystem(torch.zeros(0, 0, dtype=DT), torch.zeros(0, dtype=DT), torch.zeros(1, 0, dtype=DT))
    problem = tm.TrackingProblem(plant, none, 0.1, 0.001, 0.5, 2)
    K = problem.ground_truth().K
    assert tracking.tracking_ratio(problem, K).tolist() == [0.0]
