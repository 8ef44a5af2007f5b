"""python-control conversions: plants in and out, the window controller, the closed loop.

The truths: python-control's own ``c2d`` (scipy's zero-order hold), the plant matrices handed
in, the window's definition written out with plain index arithmetic (SPEC section 3), and the
project's own evaluation (rollout from its warm start, tracking RMS).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import torch

from torch_msql.extras import INSTALL_HINT
from torch_msql.errors import MsqlInputError
from torch_msql.run.build import build_problem
from torch_msql.run.config import apply_overrides, load_config
from torch_msql.system import control_io
from torch_msql.system.evaluation import closed_loop_matrix, rollout, tracking_rms, warm_start
from torch_msql.system.exosystem import Exosystem
from torch_msql.system.plant import LinearPlant
from torch_msql.system.problem import TrackingProblem

ct = pytest.importorskip("control")

EPS = np.finfo(np.float64).eps
RNG_SEED = 7


def _inverter_continuous(Ro=50.0):
    Lf, Cf, r = 3.56e-3, 9.92e-6, 0.4
    Ac = np.array([[-1 / (Ro * Cf), 1 / Cf], [-1 / Lf, -r / Lf]])
    return ct.ss(Ac, [[0.0], [1 / Lf]], [[1.0, 0.0]], 0)


def _random_continuous(rng, n=3, m=2, p=2):
    return ct.ss(rng.standard_normal((n, n)), rng.standard_normal((n, m)), rng.standard_normal((p, n)), 0)


def _expm_tolerance(sys, T: float) -> float:
    """A bound on the relative error of the zero-order hold: u kappa with Higham's upper bound
    ``kappa <= |X| e^|X| / |e^X|`` on the condition of the exponential of ``X = [[A, B], [0, 0]] T``,
    times 10 for the rounding of two independent scaling-and-squaring implementations."""
    n, m = sys.nstates, sys.ninputs
    X = np.zeros((n + m, n + m))
    X[:n, :n], X[:n, n:] = sys.A, sys.B
    X *= T
    norm = np.linalg.norm(X, 2)
    kappa = max(1.0, norm * np.exp(norm) / np.linalg.norm(scipy.linalg.expm(X), 2))
    return 10 * EPS * kappa


def _rel(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / max(np.linalg.norm(b), EPS))


# -- plants in and out ---------------------------------------------------------------------------

def test_continuous_is_discretized_as_c2d_zoh():
    rng = np.random.default_rng(RNG_SEED)
    for systems, T in (([_inverter_continuous()], 1e-4),
                       ([_random_continuous(rng) for _ in range(3)], 0.05)):
        plant = LinearPlant.from_control(systems, T=T)
        assert plant.batch == len(systems) and plant.sampling_period == T
        for b, sys_c in enumerate(systems):
            ref = ct.c2d(sys_c, T, "zoh")
            tol = _expm_tolerance(sys_c, T)
            assert _rel(plant.A[b].numpy(), ref.A) <= tol
            assert _rel(plant.B[b].numpy(), ref.B) <= tol
            np.testing.assert_array_equal(plant.C[b].numpy(), ref.C)


def test_discrete_passes_through():
    rng = np.random.default_rng(RNG_SEED)
    A, B, C = rng.standard_normal((3, 3)), rng.standard_normal((3, 2)), rng.standard_normal((1, 3))
    plant = LinearPlant.from_control(ct.ss(A, B, C, 0, dt=0.1))
    assert plant.batch == 1 and plant.sampling_period == 0.1
    for got, want in zip((plant.A, plant.B, plant.C), (A, B, C)):
        np.testing.assert_array_equal(got[0].numpy(), want)
    assert LinearPlant.from_control(ct.ss(A, B, C, 0, dt=True)).sampling_period is None
    assert LinearPlant.from_control(ct.ss(A, B, C, 0, dt=True), T=0.2).sampling_period == 0.2
    assert LinearPlant.from_control(ct.ss(A, B, C, 0, dt=0.1), T=0.1).sampling_period == 0.1


def test_a_list_is_a_batch_of_episodes():
    rng = np.random.default_rng(RNG_SEED)
    systems = [ct.ss(rng.standard_normal((2, 2)), rng.standard_normal((2, 1)), rng.standard_normal((1, 2)), 0,
                     dt=1e-3) for _ in range(4)]
    systems[2] = ct.ss(systems[2].A, systems[2].B, systems[2].C, 0, dt=True)   # unspecified: agrees
    plant = LinearPlant.from_control(systems)
    assert plant.batch == 4 and plant.sampling_period == 1e-3
    for b, s in enumerate(systems):
        np.testing.assert_array_equal(plant.A[b].numpy(), s.A)
        np.testing.assert_array_equal(plant.B[b].numpy(), s.B)


def _refusals():
    A, B, C = np.array([[0.5, 0.1], [0.0, 0.7]]), np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]])
    d = lambda dt, D=0.0: ct.ss(A, B, C, D, dt=dt)  # noqa: E731
    return [
        ("dt mismatch", lambda: LinearPlant.from_control([d(0.1), d(0.2)]), "sampling periods differ"),
        ("T against dt", lambda: LinearPlant.from_control(d(0.1), T=0.2), "disagrees with system 0's dt"),
        ("continuous, no T", lambda: LinearPlant.from_control(d(0)), "give T"),
        ("continuous and discrete, no T", lambda: LinearPlant.from_control([d(0.1), d(0)]), "give T"),
        ("D != 0", lambda: LinearPlant.from_control(d(0.1, D=0.5)), "D != 0"),
        ("sizes", lambda: LinearPlant.from_control([d(0.1), ct.ss(np.eye(3) * 0.5, np.ones((3, 1)),
                                                                  np.ones((1, 3)), 0, dt=0.1)]), "(n, m, p)"),
        ("not a StateSpace", lambda: LinearPlant.from_control(ct.tf([1], [1, 0.5], dt=0.1)), "control.ss(sys)"),
        ("dt None", lambda: LinearPlant.from_control(d(None)), "dt=None"),
        ("bad T", lambda: LinearPlant.from_control(d(0), T=-1.0), "T = -1.0"),
        ("no systems", lambda: LinearPlant.from_control([]), "no systems"),
    ]


@pytest.mark.parametrize("case", _refusals(), ids=lambda c: c[0])
def test_bad_systems_are_refused_with_one_line(case):
    _, call, phrase = case
    with pytest.raises(MsqlInputError) as info:
        call()
    message = str(info.value)
    assert phrase in message and "\n" not in message


def test_to_control_round_trip():
    plant = build_problem(load_config("configs/mimo.yaml")).plant
    sys_d = plant.to_control(0)
    assert sys_d.isdtime(strict=True) and sys_d.dt is True            # no period known: unspecified
    np.testing.assert_array_equal(sys_d.D, np.zeros((2, 2)))
    back = LinearPlant.from_control(sys_d)
    for M in ("A", "B", "C"):
        assert torch.equal(getattr(back, M), getattr(plant, M))
    inverters = LinearPlant.from_control([_inverter_continuous(Ro) for Ro in (40.0, 60.0)], T=1e-4)
    last = inverters.to_control(-1)
    assert last.dt == 1e-4 and inverters.to_control(0, dt=2e-4).dt == 2e-4
    again = LinearPlant.from_control([inverters.to_control(i) for i in range(2)])
    assert again.sampling_period == 1e-4 and torch.equal(again.A, inverters.A) and torch.equal(again.B, inverters.B)
    with pytest.raises(IndexError):
        inverters.to_control(2)


def test_discretized_plants_keep_their_sampling_period():
    """from_continuous and ups_inverter record T, per episode where it differs; to_control gives it
    as dt (checked against c2d at that dt), and so does the plant a TrackingProblem broadcasts."""
    inverter = LinearPlant.ups_inverter(Ro=[40.0, 60.0], T=[1e-4, 2e-4])
    assert inverter.sampling_period == (1e-4, 2e-4)
    for b, (Ro, T) in enumerate(((40.0, 1e-4), (60.0, 2e-4))):
        sys_d, ref = inverter.to_control(b), ct.c2d(_inverter_continuous(Ro), T, "zoh")
        assert sys_d.dt == T and _rel(sys_d.A, ref.A) <= _expm_tolerance(_inverter_continuous(Ro), T)
    sys_c = _random_continuous(np.random.default_rng(RNG_SEED))
    plant = LinearPlant.from_continuous(*(torch.as_tensor(M) for M in (sys_c.A, sys_c.B, sys_c.C)), 0.05)
    assert plant.sampling_period == 0.05 and plant.to_control().dt == 0.05
    assert LinearPlant(plant.A, plant.B, plant.C).to_control().dt is True     # plain matrices: unknown
    ref = Exosystem.sinusoid(freq_hz=[40.0, 50.0, 60.0], amplitude=1.0, phase=0.0, T=1e-4)     # 3 episodes
    problem = TrackingProblem(LinearPlant.ups_inverter(), ref, Q=0.1, R=1e-3, gamma=0.009, window=2)
    assert problem.plant.batch == 3 and problem.plant.to_control(2).dt == 1e-4
    assert build_problem(load_config("configs/paper.yaml")).plant.to_control().dt == 1e-4


# -- the exported controller ---------------------------------------------------------------------

def test_controller_is_the_window_policy():
    """Driven by arbitrary y and w, the controller's u is -K [u[k-1..k-N]; y[k-1..k-N]; w[k-N]]."""
    m, p, q, N, steps = 2, 3, 2, 3, 12
    gen = torch.Generator().manual_seed(RNG_SEED)
    K = torch.randn(m, (m + p) * N + q, generator=gen, dtype=torch.float64)
    y = torch.randn(steps, p, generator=gen, dtype=torch.float64).numpy()
    w = torch.randn(steps, q, generator=gen, dtype=torch.float64).numpy()
    ctrl = control_io.controller_to_control(K, N, p, q, dt=0.5)
    assert (ctrl.ninputs, ctrl.noutputs, ctrl.nstates, ctrl.dt) == (p + q, m, N * (m + p + q), 0.5)
    got = ct.forced_response(ctrl, T=np.arange(steps) * 0.5, U=np.vstack([y.T, w.T])).outputs.reshape(m, steps).T
    u = np.zeros((steps, m))
    past = lambda v, k, j: v[k - j] if k - j >= 0 else np.zeros(v.shape[1])  # noqa: E731  zero before 0
    for k in range(steps):
        zp = np.concatenate([past(u, k, j) for j in range(1, N + 1)] + [past(y, k, j) for j in range(1, N + 1)]
                            + [past(w, k, N)])
        u[k] = -K.numpy() @ zp
    np.testing.assert_allclose(got, u, rtol=0, atol=1e-12 * np.abs(u).max())


def test_controller_refuses_a_gain_of_the_wrong_size():
    with pytest.raises(MsqlInputError, match="K has 7 columns"):
        control_io.controller_to_control(torch.zeros(1, 7), window=2, noutputs=2, nexo=2)


def _closed_loop(problem, K, episode):
    p = problem.plant.noutputs
    plant = problem.plant.to_control(episode)
    dt = problem.plant.period(episode)       # the inverter's T; None (unspecified) for matrices
    exo = control_io.exosystem_to_control(problem.exo, episode, dt)
    ctrl = control_io.controller_to_control(K, problem.window, p, problem.exo.nstates, episode, dt)
    error = ct.summing_junction(inputs=["y", "-r"], output="e", dimension=p, name="error")
    # outputs e and u (python-control 0.10.2 cannot build a loop with no inputs and one output)
    return ct.interconnect([plant, exo, ctrl, error], inplist=[], outlist=["e", "u"])


CASES = [("configs/paper.yaml", ["plant.Ro=[40.0, 60.0]", "plant.x0=[0.3, -0.2]"], 1),
         ("configs/mimo.yaml", ["plant.x0=[0.3, -0.2, 0.1, 0.5]"], 0)]


@pytest.mark.parametrize("path, overrides, episode", CASES, ids=["paper", "mimo"])
def test_closed_loop_in_python_control_reproduces_the_tracking_rms(path, overrides, episode):
    config = apply_overrides(load_config(path), overrides)
    problem = build_problem(config)
    K = problem.ground_truth().K
    A, C = problem.plant.A[episode].numpy(), problem.plant.C[episode].numpy()
    F, x0, w0 = problem.exo.F[episode].numpy(), problem.x0[episode].numpy(), problem.exo.w0[episode].numpy()
    N, power = problem.window, np.linalg.matrix_power
    # the warm start, written out: N zero inputs from x0, so the window holds y[N-1..0], w[N-1..0]
    start = warm_start(problem)
    window = np.concatenate([np.zeros(N * problem.plant.ninputs)]
                            + [C @ power(A, N - j) @ x0 for j in range(1, N + 1)]
                            + [power(F, N - j) @ w0 for j in range(1, N + 1)])
    np.testing.assert_allclose(control_io.controller_state(start.window, episode), window, rtol=1e-13, atol=1e-15)
    X0 = np.concatenate([power(A, N) @ x0, power(F, N) @ w0, window])

    steps, tail = config["evaluation"]["steps"], config["evaluation"]["tail"]
    loop = _closed_loop(problem, K, episode)
    assert loop.nstates == X0.size and loop.ninputs == 0
    p = problem.plant.noutputs
    dt = problem.plant.period(episode) or 1.0
    e = ct.forced_response(loop, T=np.arange(steps) * dt, X0=X0).outputs[:p].T               # (steps, p)
    own = rollout(problem, K, steps).e[episode]
    np.testing.assert_allclose(e, own.numpy(), rtol=0, atol=1e-9 * float(own.abs().max()))
    rms = tracking_rms(torch.as_tensor(e).unsqueeze(0), tail)
    rms_own = tracking_rms(own.unsqueeze(0), tail)
    assert abs(float(rms[0]) - float(rms_own[0])) <= 1e-9 * float(rms_own[0])

    # the loop without reference (what margins are computed on), state [x; ubar; ybar; wbar] in
    # both: python-control's positive feedback of the controller's y-channels is the project's map
    ctrl = control_io.controller_to_control(K, N, p, problem.exo.nstates, episode, problem.plant.period(episode))
    loop_y = ct.feedback(problem.plant.to_control(episode), ctrl[:, :p], sign=1)
    own_map = closed_loop_matrix(problem, K)[episode].numpy()
    np.testing.assert_allclose(loop_y.A, own_map, rtol=0, atol=1e-13 * np.abs(own_map).max())


def test_missing_control_is_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "control", None)       # import control -> ImportError
    with pytest.raises(MsqlInputError) as info:
        LinearPlant.from_control([])
    assert str(info.value) == INSTALL_HINT and 'pip install -e ".[control]"' in str(info.value)


def test_docs_snippet_runs(capsys):
    """The user guide's python-control example runs and its two tracking RMS agree."""
    readme = (Path(__file__).resolve().parents[2] / "docs" / "guide" / "python-api.md").read_text()
    section = readme.split("\n## python-control\n", 1)[1]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    exec(compile(code, "docs/guide/python-api.md (python-control)", "exec"), {})
    first, second = capsys.readouterr().out.splitlines()[:2]
    rms_control, rms_own = map(float, first.split())
    assert abs(rms_control - rms_own) <= 1e-9 * rms_own and "phase margin" in second
