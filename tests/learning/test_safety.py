"""Safe adoption and the noise-robust admissibility test (learning/safety.py, issue 13).

Truth: the model-based H*, K* and closed-loop radii (riccati.py, evaluation.py), a Monte-Carlo
spread for the standard error, and the exact back-off arithmetic."""

import copy

import pytest
import torch

import torch_msql as tm
from torch_msql.learning.features import greedy_gain, kernel_to_theta, quadratic_features
from torch_msql.learning.policy_iteration import PolicyIterationLearner
from torch_msql.learning.safety import MAX_BACKTRACKS, eigenvalue_error
from torch_msql.learning.status import Status
from torch_msql.run.build import build_learner, build_problem
from torch_msql.run.config import apply_overrides, load_config
from torch_msql.system.evaluation import closed_loop_radius

DT = torch.float64


def test_eigenvalue_error_matches_the_monte_carlo_spread():
    """200 replications of one least squares (a PSD kernel with a zero eigenvalue, Gaussian
    target noise): the standard error the formula gives from one replication's residual matches
    the spread of lambda_min over all of them (to the accuracy 200 samples allow)."""
    g = torch.Generator().manual_seed(0)
    l, rows, reps = 4, 300, 200
    V = torch.linalg.qr(torch.randn(l, l, generator=g, dtype=DT))[0]
    H = V @ torch.diag(torch.tensor([0.0, 0.5, 1.0, 2.0], dtype=DT)) @ V.T
    z = torch.randn(1, rows, l, generator=g, dtype=DT).expand(reps, -1, -1)
    Phi = quadratic_features(z)
    Y = (Phi * kernel_to_theta(H)).sum(-1) + 0.05 * torch.randn(reps, rows, generator=g, dtype=DT)
    theta = torch.linalg.lstsq(Phi, Y.unsqueeze(-1)).solution.squeeze(-1)
    Hs = torch.stack([tm.learning.features.theta_to_kernel(t, l) for t in theta])
    lam = torch.linalg.eigvalsh(Hs)[:, 0]
    se = eigenvalue_error(Phi, Y, Hs)
    spread = float(lam.std())
    assert 0.8 < float(se.median()) / spread < 1.25, (float(se.median()), spread)
    # exact data: no residual, no margin
    exact = (Phi * kernel_to_theta(H)).sum(-1)
    assert float(eigenvalue_error(Phi[:1], exact[:1], H.unsqueeze(0))[0]) < 1e-12
    # rows that blew up decide nothing (NaN), and leave the other episodes' errors as they were
    blown = Phi[:2].clone()
    blown[1, 3, 0] = float("inf")
    both = eigenvalue_error(blown, Y[:2], Hs[:2])
    assert torch.isnan(both[1]) and torch.allclose(both[:1], eigenvalue_error(Phi[:1], Y[:1], Hs[:1]), rtol=1e-12)


def _gamma09(method, noise, seed=0, samples=1000, iterations=12, episodes=3, **extra):
    """The paper's plant at gamma 0.9 (configs/paper_gamma09.yaml), gaussian probing 0.05 of the
    reference, beta 0, measurement noise ``noise`` of the 1 V reference in every episode."""
    return apply_overrides(load_config("configs/paper_gamma09.yaml"), {
        "seed": seed, "learner.method": method, "learner.samples": samples, "learner.beta": 0.0,
        "learner.reuse": "none",
        "learner.exploration.signal": "gaussian", "learner.exploration.scale": 0.05,
        "learner.max_iterations": iterations, "noise.measurement": [noise] * episodes,
        "evaluation.steps": 200, "logging.tensorboard": False, "logging.progress": "never", **extra})


def _learn(config):
    problem = build_problem(config)
    learner = build_learner(config, problem)
    while not learner.done:
        learner.step()
    return problem, learner


@pytest.mark.slow
def test_admissibility_test_passes_a_stabilizing_gain_on_noisy_data_and_fails_a_destabilizing_one():
    """One policy evaluation at measurement noise 1e-3 (the issue: every noise level used to be
    not_admissible for K0 = 0): K0 = 0 (radius 0.899) passes in at least half of 8 episodes
    (one that fails is evaluated again on fresh data, up to 7 times); a gain with sqrt(gamma)
    radius > 1 fails in every episode, on the same kind of data."""
    config = _gamma09("policy_iteration", 1e-3, samples=2000, iterations=1, episodes=8)
    problem = build_problem(config)
    learner = build_learner(config, problem)
    learner.step()
    assert int(learner.rule.test[0].sum()) >= 4, learner.rule.test
    bad = torch.full((problem.batch, 1, problem.nzp), 0.0, dtype=DT)
    bad[..., 2] = -1.5                                                   # feedback of y[k-1]
    radius = closed_loop_radius(problem, bad)
    assert bool((radius * 0.9 ** 0.5 > 1.0).all()), radius
    other = PolicyIterationLearner(problem, learner.settings, learner.probing, K0=bad)
    other.step()
    assert not bool(other.rule.test[0].any()), other.rule.test
    # exact data: K0 = 0 passes as well
    exact = _gamma09("policy_iteration", 0.0, samples=200, iterations=1, episodes=1)
    problem0 = build_problem(exact)
    pi0 = build_learner(exact, problem0)
    pi0.step()
    assert bool(pi0.rule.test[0].all())


@pytest.mark.slow
@pytest.mark.parametrize("method", ["value_iteration", "hybrid", "policy_iteration"])
def test_noise_1e3_at_gamma09_never_diverges_and_policy_iteration_is_admissible(method):
    """The issue's must-show: the paper's plant at gamma 0.9 with measurement noise 1e-3 of the
    reference, six episodes of seed 0 in one run (each episode's probing and noise are keyed by its
    index: six independent realizations, the first three those of the former seed-0 run of three,
    in a third of the time of two runs): no episode diverged (nor not_admissible, nor non_finite). Policy
    iteration (whose gains the admissibility test certifies) also ends on gains that stabilize
    the loop (model-side check) and cost little. Value iteration's and the hybrid's do not
    always: their value-iteration phase holds gains that only stayed within the growth bound,
    which cannot certify (measured on the former runs of two seeds of three episodes: the hybrid's
    seed 1, episode 0 ended held_gain at excess cost 0.34)."""
    problem, learner = _learn(_gamma09(method, 1e-3, episodes=6))
    status = learner.status()
    assert not {"diverged", "not_admissible", "non_finite"} & set(status), status
    if method != "policy_iteration":
        return
    radius = closed_loop_radius(problem, learner.K)
    assert bool((radius < 1.0).all()), radius
    truth = problem.ground_truth()
    from torch_msql.system.policy_cost import excess_cost
    excess = excess_cost(problem, learner.K, truth.K, truth.H[:, -1:, -1:])
    assert bool((excess < 0.1).all()), excess


def _stable_start(config):
    """A VI (or PI) learner stepped twice on exact data, and a gain that destabilizes the plant
    (feedback of -10 y[k-1]: radius 2.07)."""
    problem = build_problem(config)
    learner = build_learner(config, problem)
    learner.step()
    learner.step()
    m, nzp = 1, problem.nzp
    K_bad = torch.zeros(problem.batch, m, nzp, dtype=DT)
    K_bad[..., 2] = -10.0
    assert bool((closed_loop_radius(problem, K_bad) > 2).all())
    return problem, learner, K_bad


def test_a_destabilizing_value_iteration_update_is_held_and_the_status_says_so():
    """Exact data, two episodes: the kernel handed to episode 0 has a destabilizing greedy gain;
    the next iteration's restarted behaviour grows past the hold bound, so that update is not
    adopted: H goes halfway back to the last safe kernel (exactly), K is its greedy gain, and
    the episode ends held_gain (not diverged) with the growth in its message. Episode 1 beside
    it takes its ordinary update."""
    config = _gamma09("value_iteration", 0.0, samples=60, iterations=3, episodes=2,
                      **{"learner.exploration.segment": 30})
    problem, learner, K_bad = _stable_start(config)
    H_safe = learner.safety.H.clone()            # its gain ran iteration 2 within the bound
    assert bool(learner.safety.known.all())
    H_bad = learner.H.clone()
    Huu = H_bad[:1, -1:, -1:]
    H_bad[:1, -1:, :-1] = Huu @ K_bad[:1]
    H_bad[:1, :-1, -1:] = H_bad[:1, -1:, :-1].mT
    K_start = greedy_gain(H_bad, 1)
    assert torch.allclose(K_start[0], K_bad[0])
    learner.H, learner.K = H_bad, K_start.clone()
    learner.step()                               # iteration 3 runs K_bad in episode 0
    assert learner.monitor.growth[0] > 1e3
    expected = H_safe[0] + 0.5 * (H_bad[0] - H_safe[0])
    assert torch.allclose(learner.H[0], expected, rtol=0, atol=1e-15)
    assert torch.allclose(learner.K[0], greedy_gain(expected.unsqueeze(0), 1)[0])
    assert torch.allclose(learner.K[1], greedy_gain(learner.H[1:], 1)[0])      # episode 1: its own update
    assert not torch.equal(learner.K[1], K_start[1])
    detail = learner.status_details()[0]
    assert detail["status"] == Status.HELD_GAIN == learner.status()[0]
    assert "not adopted" in detail["message"] and "grew to" in detail["message"]
    assert "backed off halfway" in detail["message"] and detail["held"] == 1
    assert learner.status()[1] != Status.HELD_GAIN and learner.status_details()[1]["held"] == 0
    assert not bool(learner.failed.any())        # it goes on learning


def test_held_value_iteration_goes_on_and_recovers():
    """After the hold the learner runs on from the backed-off kernel and converges to K* (exact
    data), with the hold counted in an ok message."""
    config = _gamma09("value_iteration", 0.0, samples=60, iterations=60, episodes=1,
                      **{"learner.beta": 4.0, "learner.exploration.segment": 30})
    problem, learner, K_bad = _stable_start(config)
    H_bad = learner.H.clone()
    H_bad[:, -1:, :-1] = H_bad[:, -1:, -1:] @ K_bad
    H_bad[:, :-1, -1:] = H_bad[:, -1:, :-1].mT
    learner.H, learner.K = H_bad, K_bad.clone()
    while not learner.done:
        learner.step()
    detail = learner.status_details()[0]
    assert detail["status"] == Status.OK and detail["held"] >= 1 and "not adopted" in detail["message"]
    truth = problem.ground_truth()
    assert float((learner.K - truth.K).abs().max()) < 1e-6


def test_a_destabilizing_policy_iteration_gain_is_backed_off_towards_the_admissible_one():
    """Policy iteration evaluates a destabilizing gain: its evaluation fails the test, K backs
    off halfway towards the last admissible gain (exactly), H is that gain's evaluation, and the
    status is held_gain (not not_admissible, which is kept for the initial gain)."""
    config = _gamma09("policy_iteration", 0.0, samples=60, iterations=3, episodes=1)
    problem, learner, K_bad = _stable_start(config)
    K_safe, H_safe = learner.safety.K.clone(), learner.safety.H.clone()
    assert bool(learner.safety.known.all())
    learner.K = K_bad.clone()
    learner.step()
    assert not bool(learner.rule.test[0].any())
    assert torch.allclose(learner.K, K_safe + 0.5 * (K_bad - K_safe), rtol=0, atol=1e-15)
    assert torch.equal(learner.H, H_safe)
    assert learner.status() == [Status.HELD_GAIN]
    message = learner.status_details()[0]["message"]     # its growth or its evaluation says so
    assert "not adopted" in message and ("not admissible" in message or "grew to" in message)


def test_an_inadmissible_initial_gain_is_retried_then_not_admissible():
    """K0 itself destabilizing (built directly, past the model-side check): evaluated
    MAX_BACKTRACKS + 1 times on fresh data, then frozen not_admissible with K0 kept."""
    config = _gamma09("policy_iteration", 0.0, samples=60, iterations=20, episodes=1)
    problem = build_problem(config)
    template = build_learner(config, problem)
    bad = torch.zeros(1, 1, problem.nzp, dtype=DT)
    bad[..., 2] = -1.5
    learner = PolicyIterationLearner(problem, template.settings, template.probing, K0=bad)
    while not learner.done:
        learner.step()
    assert learner.iteration == MAX_BACKTRACKS + 1
    assert learner.status() == [Status.NOT_ADMISSIBLE]
    assert torch.equal(learner.K, bad)
    assert "initial gain" in learner.status_details()[0]["message"]


def test_safety_state_round_trips_through_state_dict():
    config = _gamma09("policy_iteration", 1e-3, samples=200, iterations=4, episodes=2)
    problem = build_problem(config)
    a = build_learner(config, problem)
    a.step()
    a.step()
    sd = copy.deepcopy(a.state_dict())
    b = build_learner(config, build_problem(config))
    b.load_state_dict(sd)
    for key in ("H", "K", "known", "count", "streak", "last", "iteration"):
        assert torch.equal(getattr(a.safety, key), getattr(b.safety, key))
    assert a.safety.reason == b.safety.reason


# -- the loop's own growth, not the size of a transient (issue 20) -------------------------------
def _physical(name, **overrides):
    from torch_msql.studies import physical_plants
    return physical_plants.config(name, overrides)


def _behaviour(learner, K):
    """One iteration's behaviour rows under ``K`` from x0 (after the learner's warm-up), as the
    learner collects them (window start, restarted pieces): its loop estimate and the old size
    measure."""
    from torch_msql.learning.rollouts import collect
    data, _, _ = collect("window_start", learner.problem, learner.state, learner.k, K, learner.probing,
                         learner.settings.samples, 1, segment=learner.segment())
    return learner.running_loop(data.z, K), learner.monitor.size(data.z)


def _built(config):
    problem = build_problem(config)
    return problem, build_learner(config, problem), problem.ground_truth()


def _measured_configs(names=None):
    """The physical plants (``names``: those of them; None: all) and the paper's at gamma 0.9."""
    from torch_msql.studies import physical_plants
    configs = {name: physical_plants.config(name) for name in names or physical_plants.names()}
    configs["paper_gamma09"] = _gamma09("value_iteration", 0.0, episodes=1, samples=30)
    return configs


# the issue's kinds: a set point in newtons, an integrator sampled fast, open-loop unstable with
# two outputs, kN and cm
ISSUE_PLANTS = ("cruise_control", "aircraft_pitch", "cart_pendulum", "quarter_car")


def test_the_loop_radius_from_behaviour_data_is_the_closed_loop_radius():
    """On every physical plant and the paper's (and the cart-pendulum with a redundant window,
    pN = 6 > n = 4, whose windows span a proper subspace): the radius fitted from one
    iteration's behaviour rows under K*, K = 0 and 2 K* is the model's closed-loop radius
    (closed_loop_matrix, read off the simulator). Tolerance: the fit's rounding, eps times the
    registers' condition number (1e9 for the aircraft pitch at T 10 ms: measured 3e-8)."""
    configs = _measured_configs()
    configs["cart_pendulum_N3"] = _physical("cart_pendulum", **{"learner.window": 3, "learner.samples": 130})
    for name, config in configs.items():
        problem, learner, truth = _built(config)
        for K in (truth.K, torch.zeros_like(truth.K), 2 * truth.K):
            (radius, determined, resolved, _), _ = _behaviour(learner, K)
            expected = closed_loop_radius(problem, K)
            assert bool(determined.all() and resolved.all()), name
            assert torch.allclose(radius, expected.cpu(), rtol=1e-6, atol=0), (name, radius, expected)


def test_a_loop_radius_no_eigenvalue_routine_resolves_is_not_resolved(monkeypatch):
    """Where system/eigen.py returns NaN (neither torch nor NumPy converged), the loop radius is
    not trusted as resolved, so the signals' size decides (a NaN radius would otherwise pass
    every growth test)."""
    import torch_msql.learning.safety as safety
    problem, learner, truth = _built(_gamma09("value_iteration", 0.0, episodes=1, samples=30))
    (radius, determined, resolved, _), _ = _behaviour(learner, truth.K)
    assert bool(resolved.all())                            # the premise: resolved when found
    monkeypatch.setattr(safety, "spectral_radius", lambda M: torch.full(M.shape[:1], float("nan"), dtype=M.dtype))
    (radius, determined, resolved, _), _ = _behaviour(learner, truth.K)
    assert not bool(resolved.any()) and bool(torch.isnan(radius).all())


def _destabilizing(problem, truth, g, target):
    """K* plus a random direction, scaled until the closed loop's radius passes ``target``."""
    D = torch.randn(truth.K.shape, generator=g, dtype=DT) * truth.K.abs().amax()
    s = 0.01
    while float(closed_loop_radius(problem, truth.K + s * D)[0]) < target:
        s *= 1.5
    return truth.K + s * D


def _rates(configs, paths: bool):
    """Over the measured sets: stable gains (K*, K*/2, 2 K*, K = 0 where it stabilizes, and with
    ``paths`` every gain value iteration ran from K = 0) judged unsafe (false holds), gains whose
    loop grows its signals past the hold bound over one piece (K* plus random directions to
    radius 1.3, 2 and 4) judged safe (false accepts), and what the old test (size of the signals
    alone) would have held of the stable ones. Returns the counts."""
    from torch_msql.learning.safety import hold_limit
    g = torch.Generator().manual_seed(0)
    counts = dict(stable=0, false_holds=0, destabilizing=0, false_accepts=0, size_holds=0)
    for name, config in configs.items():
        problem, learner, truth = _built(config)
        gains = [truth.K, 0.5 * truth.K, 2 * truth.K, torch.zeros_like(truth.K)]
        gains += [_destabilizing(problem, truth, g, t) for t in (1.3, 2.0, 4.0, 1.3, 2.0, 4.0)]
        if paths:
            run = build_learner(config, problem)
            while not run.done:
                gains.append(run.K.clone())
                run.step()
        limit = hold_limit(config["learner"]["divergence_limit"])
        for K in gains:
            loop, size = _behaviour(learner, K)
            unsafe, _ = learner.grew(torch.ones(1, dtype=torch.bool), size, loop)
            radius = float(closed_loop_radius(problem, K)[0])
            if radius < 1:
                counts["stable"] += 1
                counts["false_holds"] += int(unsafe[0])
                counts["size_holds"] += int(size[0] > limit)
            elif radius ** loop[3] > limit:
                counts["destabilizing"] += 1
                counts["false_accepts"] += int(~unsafe[0])
    return counts


def test_a_stable_gains_transient_from_rest_is_never_held_and_a_destabilizing_gain_never_adopted():
    """The measured sets of :func:`_rates` on the issue's kinds of plant and the paper's at gamma
    0.9: no false hold, no false accept (measured: 0 of 17 and 0 of 31). The stable set holds the
    cases that matter: the size of the signals alone (the old test) would hold 6 of them."""
    counts = _rates(_measured_configs(ISSUE_PLANTS), paths=False)
    assert counts["false_holds"] == 0 and counts["false_accepts"] == 0, counts
    assert counts["stable"] >= 15 and counts["destabilizing"] >= 25, counts
    assert counts["size_holds"] >= 5, counts


@pytest.mark.slow
def test_no_false_hold_along_value_iterations_paths_on_the_physical_plants():
    """The same on all the physical plants, with every gain that value iteration ran from K = 0
    on each in the stable or destabilizing set, under lqt and (but the cart-pendulum, two outputs
    and one force) servo (measured: 0 false holds of 299 stable gains, of which the old test would
    have held 95, and 0 false accepts of 122; lqt alone gave 294 and 67 before its stopping rule
    could leave the reference's block out, which shortened its paths to 216 stable gains)."""
    from torch_msql.studies import physical_plants
    configs = _measured_configs()
    configs.update({f"{name} servo": physical_plants.config(name, {"cost.formulation": "servo"})
                    for name in physical_plants.names() if name != "cart_pendulum"})
    counts = _rates(configs, paths=True)
    assert counts["false_holds"] == 0 and counts["false_accepts"] == 0, counts
    assert counts["stable"] >= 250 and counts["destabilizing"] >= 60, counts


def test_backing_off_towards_a_safe_kernel_without_a_gain_moves_the_gain():
    """The zero H^0 whose K^0 ran is the safe kernel of an episode whose first update was
    refused: halfway to it in H is H scaled, with the running gain as its greedy one, so the
    back-off would run the unsafe gain again. There K goes halfway to the safe gain; towards a
    safe kernel with a gain of its own, K stays the greedy gain of the halfway kernel."""
    from torch_msql.learning.safety import SafeGain
    g = torch.Generator().manual_seed(0)
    l, m = 4, 1
    M = torch.randn(2, l, l, generator=g, dtype=DT)
    H = M @ M.mT + l * torch.eye(l, dtype=DT)                   # the running kernel, H_uu > 0
    K = greedy_gain(H, m)
    H_safe = torch.stack([torch.zeros(l, l, dtype=DT), torch.eye(l, dtype=DT)])
    K_safe = torch.zeros(2, m, l - m, dtype=DT)                 # K^0 = 0 (episode 0), greedy of I (episode 1)
    safety = SafeGain(H_safe, K_safe)
    mask = torch.tensor([True, True])
    Hb, Kb = safety.kernel_back_off(mask, H, K, torch.tensor([0.5, 0.5], dtype=torch.float64), m)
    assert torch.allclose(Kb[0], 0.5 * K[0], rtol=1e-15, atol=0)            # halfway in K
    # the premise: halfway in H alone (H scaled) would have left the running gain
    assert torch.allclose(greedy_gain(0.5 * H[:1], m), K[:1], rtol=1e-13, atol=0)
    assert not torch.allclose(Kb[0], K[0], rtol=1e-3, atol=0)
    assert torch.allclose(Kb[1], greedy_gain(0.5 * (H[1:] + H_safe[1:]), m)[0], rtol=1e-14, atol=0)
    assert torch.allclose(Hb, 0.5 * (H + H_safe), rtol=1e-15, atol=0)
