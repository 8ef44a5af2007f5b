"""Rows kept across collections (``learner.reuse``, learning/kept_rows.py): the compressed
factor solves the same least squares as a fresh solve on every row, value iteration swept on the
kept rows reaches the Riccati truth, and the settings that are not exact are refused."""

from __future__ import annotations

import pytest
import torch

import torch_msql as tm
from torch_msql.errors import ConfigError
from torch_msql.learning.features import quadratic_features, quadratic_form
from torch_msql.learning.identifiability import exact_invariants, exosystem_invariants
from torch_msql.learning.kept_rows import KeptRows, check_reuse, parse_reuse
from torch_msql.learning.lstsq import solve_bellman_lstsq
from torch_msql.learning.rollouts import Transitions
from torch_msql.system.noise import Noise

from conftest import max_abs

DT = torch.float64


def _rows(batch: int, rows: int, l: int, seed: int, scale: float = 1.0) -> Transitions:
    g = torch.Generator().manual_seed(seed)
    z = scale * torch.randn(batch, rows, l, generator=g, dtype=DT)
    zp_end = scale * torch.randn(batch, rows, l - 1, generator=g, dtype=DT)
    cost = torch.rand(batch, rows, generator=g, dtype=DT)
    return Transitions(z, cost, zp_end, torch.full((batch,), 0.9, dtype=DT), rows)


def _cat(parts: list[Transitions]) -> Transitions:
    return Transitions(*(torch.cat([getattr(p, k) for p in parts], 1) for k in ("z", "cost", "zp_end")),
                       parts[0].discount, sum(p.steps for p in parts))


def _targets(data: Transitions, H, K):
    """The one-step targets the plain learner builds (value_iteration.targets), written out."""
    z_end = torch.cat([data.zp_end, -(data.zp_end @ K.transpose(-1, -2))], -1)
    return quadratic_features(data.z), data.cost + data.discount.unsqueeze(-1) * quadratic_form(H, z_end)


@pytest.mark.parametrize("sizes", [(40, 25, 60), (10, 30)])        # some blocks shorter than f = 28
def test_compressed_rows_solve_the_least_squares_on_every_row(sizes):
    l, batch = 7, 3
    parts = [_rows(batch, n, l, seed, scale=10.0 ** i) for i, (seed, n) in enumerate(zip((1, 2, 3), sizes))]
    kept = KeptRows(None, parts[0].discount, 1)
    for part in parts:
        kept.add(part)
        kept.commit()
    g = torch.Generator().manual_seed(9)
    H = torch.randn(batch, l, l, generator=g, dtype=DT)
    H = H @ H.transpose(-1, -2)
    K = torch.randn(batch, 1, l - 1, generator=g, dtype=DT)
    R, QtY = kept.system(H, K)
    got = solve_bellman_lstsq(R, QtY, data_rows=kept.rows.rows, col_max=kept.rows.col_max)
    Phi, Y = _targets(_cat(parts), H, K)
    # collected rows beyond 10 times the first collection's median size count as rows of that
    # size (some of the last part's, 10 or 100 times the first's): the weighted least squares, written out
    size = _cat(parts).z.norm(dim=-1)
    limit = 10.0 * parts[0].z.norm(dim=-1).median(-1).values.unsqueeze(-1)
    w = torch.where(size > limit, (limit / size) ** 2, torch.ones_like(size))
    assert bool((w[:, :sizes[0]] == 1).all()) and bool((w[:, -sizes[-1]:] < 1).any())
    want = solve_bellman_lstsq(Phi * w.unsqueeze(-1), Y * w)
    assert torch.equal(got.rank, want.rank) and int(kept.rows.rows[0]) == sum(sizes)
    # both backward stable on the same equilibrated system: theta agrees to eps cond (relative)
    bound = 1e3 * torch.finfo(DT).eps * want.cond
    assert bool((max_abs(got.theta, want.theta) <= bound * want.theta.abs().amax(-1)).all())
    assert torch.allclose(got.cond, want.cond, rtol=1e-8)


def test_invariants_from_the_factor_are_those_of_the_rows():
    """A redundant input (u(k-2) = u(k-1) on every row) and a sinusoid's amplitude invariant."""
    l, batch = 7, 2
    data = _rows(batch, 50, l, 4)
    z = data.z.clone()
    z[..., 1] = z[..., 0]
    exo = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4)
    F, w0 = exo.F.expand(batch, 2, 2), exo.w0.expand(batch, 2)
    w, ws = w0, []
    for _ in range(50):
        ws.append(w)
        w = (F @ w.unsqueeze(-1))[..., 0]
    z[..., 4:6] = torch.stack(ws, 1)
    exo_inv = exosystem_invariants(F, w0, l, 4)
    want = exact_invariants(z, exo_inv, 1)
    kept = KeptRows(None, data.discount, 1)
    for half in (slice(0, 20), slice(20, 50)):
        kept.add(data._replace(z=z[:, half], cost=data.cost[:, half], zp_end=data.zp_end[:, half]))
        kept.commit()
    got = kept.invariants(exo_inv)
    assert torch.equal(got.count, want.count) and torch.equal(got.linear, want.linear) and int(want.count[0]) > 1
    # the same subspace: projectors agree to rounding
    P = lambda b: b @ b.transpose(-1, -2)                                  # noqa: E731
    assert float((P(got.basis) - P(want.basis)).abs().max()) < 1e-10


def _paper(gamma: float, noise: float | None = None, batch: int = 1) -> tm.TrackingProblem:
    plant = tm.LinearPlant.ups_inverter()
    ref = tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4)
    problem = tm.TrackingProblem(plant, ref, 0.1, 0.001, gamma, 2, batch=batch)
    if noise is not None:
        problem.noise = Noise(noise, 0.0, problem.batch, seed=0)
    return problem


def _learner(problem, reuse: str, samples: int, max_iterations: int, seed: int = 0) -> tm.MultistepQLearner:
    settings = tm.LearnerSettings(beta=0.0, samples=samples, max_iterations=max_iterations, reuse=reuse)
    probing = tm.Probing("gaussian", 0.05, problem.batch, 1, seed=seed)
    return tm.MultistepQLearner(problem, settings, probing)


def test_reuse_all_reaches_the_riccati_gain_in_few_collections():
    """Noise-free: the one-step Bellman equation of H* holds on every row, so the fixed point of
    the sweeps on the first rows is H* already (to rounding) and the second collection confirms
    it. Without reuse one-step value iteration needs many iterations at gamma 0.9 (SPEC 6)."""
    problem = _paper(0.9)
    truth = problem.ground_truth()
    learner = _learner(problem, "all", 60, 5)
    while not learner.done:
        learner.step()
    assert learner.status() == ["ok"] and learner.iteration <= 3
    assert float(max_abs(learner.K, truth.K)[0]) < 1e-7 * float(truth.K.abs().max())
    assert int(learner.kept_rows.rows.rows[0]) == 60 * learner.iteration
    plain = _learner(problem, "none", 60, 5)
    while not plain.done:
        plain.step()
    assert float(max_abs(plain.K, truth.K)[0]) > 1e3 * float(max_abs(learner.K, truth.K)[0])


def test_window_keeps_the_last_collections_only():
    problem = _paper(0.9, noise=1e-6)                    # noise: the episode does not converge
    learner = _learner(problem, "window 2", 40, 4)
    for j in range(4):
        assert bool(learner.active[0])
        learner.step()
        assert int(learner.kept_rows.rows.rows[0]) == 40 * min(j + 1, 2)


def test_resumed_learner_continues_bit_for_bit():
    problem = _paper(0.9, batch=2)
    a = _learner(problem, "all", 40, 6)
    a.settings.tol = 1e-300
    a.step()
    sd = {k: v for k, v in a.state_dict().items()}
    b = _learner(problem, "all", 40, 6)
    b.settings.tol = 1e-300
    b.load_state_dict(sd)
    a.step()
    b.step()
    assert torch.equal(a.H, b.H) and torch.equal(a.K, b.K)


@pytest.mark.parametrize("value,beta,plain,estimator,expect", [
    ("all", 4.0, True, "lstsq", "learner.beta: 0"),
    ("window 3", 1.0, True, "lstsq", "learner.beta: 0"),
    ("all", 0.0, False, "lstsq", "learner.reuse: none"),
    ("all", 0.0, True, "iv", "learner.estimator: lstsq"),
    ("some", 0.0, True, "lstsq", "expected all, none, auto or window N"),
    ("window 0", 0.0, True, "lstsq", "expected all, none, auto or window N"),
    (True, 0.0, True, "lstsq", "expected all, none, auto or window N"),
])
def test_inexact_or_bad_reuse_is_refused_with_one_line(value, beta, plain, estimator, expect):
    with pytest.raises(ConfigError, match=expect) as err:
        check_reuse(value, beta, plain, estimator)
    assert "\n" not in str(err.value)


def test_reuse_values_and_auto():
    assert [parse_reuse(v) for v in ("all", "None", 3, "window  5")] == ["all", "none", "window 3", "window 5"]
    assert check_reuse("auto", 0.0, True) == "all" and check_reuse("auto", 4.0, True) == "none"
    assert check_reuse("auto", 0.0, False) == "none" and check_reuse("auto", 0.0, True, "iv") == "none"


def test_config_refuses_multistep_reuse_with_exit_2(tmp_path, capsys):
    from torch_msql.run import train_command
    cfg = tmp_path / "c.yaml"
    cfg.write_text("learner: {reuse: all, max_iterations: 1}\nplant: {kind: ups_inverter}\n"
                   "reference: {kind: sinusoid}\nlogging: {tensorboard: false, progress: never}\n")
    code = train_command.main(["--config", str(cfg), "--run-dir", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "learner.beta: 0" in err and len(err.splitlines()) == 1


def test_kept_rows_solution_is_theta_of_its_kernel():
    """The sweep map and the final ordinary solve agree at the fixed point (noise-free rows)."""
    problem = _paper(0.9)
    learner = _learner(problem, "all", 60, 1)
    learner.step()
    kept = learner.kept_rows
    H2, _ = learner.solve_kept(kept, learner.H, learner.K)
    assert float(max_abs(H2, learner.H)[0]) < 1e-9 * float(learner.H.abs().max())


def test_relearning_drops_the_rows_of_the_old_plant():
    problem = _paper(0.9, noise=1e-6, batch=2)
    learner = _learner(problem, "all", 40, 4)
    learner.step()
    learner.relearn(torch.tensor([True, False]))
    assert learner.kept_rows.rows.rows.tolist() == [0, 40] and learner.iteration == 0


def _noisy_reuse_learner(iterations: int):
    """benchmarks/noise_reuse.py's default-probing case: the paper's inverter at gamma 0.9,
    measurement noise 1e-3, 1,000 one-step rows a collection, every row kept, three episodes."""
    from pathlib import Path

    from torch_msql.run.build import build_learner, build_probing, build_problem
    from torch_msql.run.config import apply_overrides, load_config
    config = apply_overrides(load_config(Path(__file__).resolve().parents[2] / "configs/paper_gamma09.yaml"), {
        "noise.measurement": [1e-3] * 3, "learner.samples": 1000, "learner.max_iterations": iterations,
        "learner.exploration.signal": "gaussian", "learner.exploration.scale": 0.05, "learner.beta": 0.0,
        "learner.reuse": "all", "logging.tensorboard": False})
    problem = build_problem(config)
    return config, build_learner(config, problem, build_probing(config, problem))


@pytest.mark.slow
@pytest.mark.parametrize("fallback", [True, False])
def test_sweeps_that_run_away_fall_back_to_one_sweep_and_the_episode_learns_on(fallback, monkeypatch):
    """Episode 2 runs an unstable gain in its third collection; the sweeps on its kept rows then
    carry H to overflow (measured), the target is not finite and the episode was frozen as a
    failure with that unstable gain. With the fallback it takes the one sweep from the kernel it
    started from and learns on; without it (switched off) episode 2 fails: the case is there."""
    from torch_msql.learning import kept_rows
    from torch_msql.learning import value_iteration as vi

    monkeypatch.setattr(vi, "RUNAWAY_FALLBACK", fallback)
    # the rows as they were kept then, unweighted (the weights now keep this episode from running away)
    monkeypatch.setattr(kept_rows, "WEIGHTED", False)
    _, learner = _noisy_reuse_learner(3)
    while not learner.done:
        learner.step()
    assert learner.failed.tolist() == [False, False, not fallback], learner.status_details()


@pytest.mark.slow
def test_weighted_rows_keep_an_episode_that_ran_an_unstable_gain_learning():
    """The same case over 7 collections with the rows far beyond the first collection's size
    weighted down (kept_rows.row_scales). Unweighted, the rows of the collection whose
    signals grew 10^4 times outweighed the rest 10^8 to 1: the kept system stayed near the
    rank cut-off (cond 2e7) and episode 2 held a destabilizing gain to the end (excess cost
    inf, measured); weighted, its cond stays near 1e3 and it is back at a stabilizing gain
    from the sixth collection: every episode ends with a stabilizing gain within the issue's
    1e-2 of the optimal cost, by the exact cost on the noise-free model."""
    from torch_msql.studies.noise_study import excess_cost

    config, learner = _noisy_reuse_learner(7)
    while not learner.done:
        learner.step()
    excess = excess_cost(config, learner.K)
    assert not bool(learner.failed.any()), learner.status_details()
    assert bool((excess < 1e-2).all()), excess



def test_row_scales_make_a_runaway_row_one_of_the_bound():
    """Rows up to 10 times the reference size keep scale 1; a larger row, scaled, has the
    bound's size exactly, also 1e200 times beyond it (no underflow); without a reference all
    keep 1. The reference is the median size of the finite rows, per episode."""
    from torch_msql.learning.kept_rows import OUTLIER_FACTOR, row_scales, typical_row

    z = torch.tensor([[[3.0, 4.0], [30.0, 40.0], [300.0, 400.0], [0.0, 0.0], [3e200, 4e200]],
                      [[6.0, 8.0], [0.6, 0.8], [60.0, 80.0], [6.0, 8.0], [60.0, 80.0]]], dtype=DT)
    ref = torch.tensor([5.0, 1.0], dtype=DT)            # episode 1: sizes 10, 1, 100, 10, 100
    s = row_scales(z, ref)
    assert s[0, :2].tolist() == [1.0, 1.0] and s[0, 3].item() == 1.0 and s[1, :2].tolist() == [1.0, 1.0]
    bound = torch.tensor([OUTLIER_FACTOR * 5.0] * 2 + [OUTLIER_FACTOR * 1.0] * 2, dtype=DT)
    scaled = torch.stack([z[0, 2] * s[0, 2], z[0, 4] * s[0, 4], z[1, 2] * s[1, 2], z[1, 4] * s[1, 4]])
    assert torch.allclose(scaled.norm(dim=-1), bound, rtol=1e-15)
    assert bool((row_scales(z, torch.zeros(2, dtype=DT)) == 1).all())
    # the lower of the two middle sizes: 0 5 50 500 and 1 10 10 100
    assert typical_row(z[:, :4]).tolist() == [5.0, 10.0]
    nan_row = z.clone()
    nan_row[1, 1, 0] = float("nan")                      # episode 1: 10, NaN, 100, 10, 100
    assert typical_row(nan_row).tolist()[1] == 10.0 and typical_row(nan_row[:, 1:2]).tolist() == [50.0, 0.0]


def test_row_reference_is_set_by_an_episodes_first_rows_and_cleared_with_them():
    """``row_ref``: the median row size of each episode's first collection (an episode masked
    out has none yet and takes its first own rows'), unchanged by later, larger collections,
    reset by ``clear`` (a new plant)."""
    from torch_msql.learning.kept_rows import typical_row

    first, later = _rows(2, 30, 7, 1), _rows(2, 30, 7, 2, scale=1e3)
    kept = KeptRows(None, first.discount, 1)
    kept.add(first, torch.tensor([True, False]))
    assert kept.row_ref[0] == typical_row(first.z)[0] and kept.row_ref[1] == 0
    kept.commit()
    kept.add(later)
    assert kept.row_ref.tolist() == [typical_row(first.z)[0].item(), typical_row(later.z)[1].item()]
    kept.commit()
    kept.clear(torch.tensor([True, False]))
    assert kept.row_ref[0] == 0 and kept.row_ref[1] == typical_row(later.z)[1]


@pytest.mark.slow
def test_resumed_noisy_learner_with_weighted_rows_continues_bit_for_bit():
    """The noisy case, resumed after its second collection: the third is the one whose rows are
    weighted down, against the reference the checkpoint carries (without it the third
    collection would set its own)."""
    _, a = _noisy_reuse_learner(4)
    a.step()
    a.step()
    _, b = _noisy_reuse_learner(4)
    b.load_state_dict(a.state_dict())
    b.problem.noise.load_state_dict(a.problem.noise.state_dict())     # as a run's checkpoint does
    a.step()
    b.step()
    assert torch.equal(a.kept_rows.row_ref, b.kept_rows.row_ref) and bool((a.kept_rows.row_ref > 0).all())
    assert torch.equal(a.H, b.H) and torch.equal(a.K, b.K)
