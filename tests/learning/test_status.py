"""Per-episode status: faults are flagged with their numbers, and never spoil the other episodes.

Truth is the model-based H*, K* (riccati.py) and, for the two-harmonic reference, the relation
w1^2 + w2^2 = c1, w3^2 + w4^2 = c2 that the exosystem implies in closed form.
"""

import copy
import json
import math

import pytest
import torch

import torch_msql.learning.value_iteration as learner_module
from torch_msql.run import train_command as train
from torch_msql.run.build import build_ground_truth, build_learner, build_problem
from torch_msql.run.config import resolve_config
from torch_msql.learning.features import num_features
from torch_msql.learning.identifiability import describe_direction, z_labels
from torch_msql.learning.status import MESSAGES, STATUSES, Status, message, resolve, worst
from torch_msql.learning.base import IterativeLearner
from torch_msql.learning.verdicts import add_verdict_notes, evaluation_verdicts

PAPER = {
    "name": "status",
    "plant": {"kind": "ups_inverter"},
    "reference": {"kind": "sinusoid", "freq_hz": 50.0},
    "cost": {"Q": 0.1, "R": 0.001, "gamma": 0.009},
    "learner": {"samples": 30, "max_iterations": 12,
                "exploration": {"schedule": "window_start", "signal": "paper", "scale": 0.001}},
    "evaluation": {"steps": 200},
    "logging": {"tensorboard": False},
}


def _config(**changes) -> dict:
    cfg = copy.deepcopy(PAPER)
    for dotted, value in changes.items():
        *path, last = dotted.split("__")
        node = cfg
        for key in path:
            node = node.setdefault(key, {})
        node[last] = value
    return resolve_config(cfg)


def _learn(config):
    problem = build_problem(config)
    truth = build_ground_truth(problem)
    learner = build_learner(config, problem)
    while not learner.done:
        learner.step()
    return learner, truth


def _max_abs(a, b):
    return (a - b).abs().flatten(1).amax(-1)


def test_nan_in_one_episode_spares_the_others(tmp_path, monkeypatch):
    """A NaN injected into episode 1's data at iteration 2: that episode is non_finite with the
    H and K of iteration 1, the two others converge to K* as if nothing happened."""
    config = _config(plant__Ro=[40.0, 50.0, 60.0])
    calls = {"n": 0}
    real = learner_module.collect

    def faulty(*args, **kwargs):
        data, state, k = real(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 2:
            cost = data.cost.clone()
            cost[1, 3] = math.nan
            data = data._replace(cost=cost)
        return data, state, k

    seen = {}
    monkeypatch.setattr(learner_module, "collect", faulty)
    def keep(lr, rec):
        seen.setdefault(rec["iteration"], (lr.H.clone(), lr.K.clone()))

    result = train.run_experiment(config, tmp_path / "run", echo=False, on_iteration=keep)
    assert result["status"] == ["ok", "non_finite", "ok"]
    detail = result["status_detail"][1]
    assert detail["iteration"] == 2 and "those of iteration 1" in detail["message"]
    H1, K1 = seen[1]
    f64 = dict(dtype=torch.float64)
    assert torch.equal(torch.tensor(result["H"][1], **f64), H1[1])
    assert torch.equal(torch.tensor(result["K"][1], **f64), K1[1])
    assert max(result["K_error"][0], result["K_error"][2]) < 1e-8
    assert max(result["H_error"][0], result["H_error"][2]) < 1e-10
    assert all(v is not None and math.isfinite(v) for v in result["K"][1][0])
    on_disk = json.loads((tmp_path / "run" / "result.json").read_text())
    assert on_disk["status"] == ["ok", "non_finite", "ok"]


def test_destabilizing_intermediate_policy_is_diverged_early():
    """Paper protocol (one trajectory, probing at every step) at gamma 0.9: an intermediate policy
    destabilizes the inverter. Flagged diverged long before Inf (it used to run to H ~ 1e289 and
    be reported non_finite at iteration 11); the gamma 0.009 episode beside it is unharmed."""
    config = _config(cost__gamma=[0.009, 0.9], learner__max_iterations=10,
                     learner__exploration={"schedule": "every_step", "signal": "paper", "scale": 0.001})
    learner, truth = _learn(config)
    status = learner.status()
    detail = learner.status_details()[1]
    assert status[1] == "diverged"
    assert detail["iteration"] <= 6
    assert detail["growth"] > 1e6 and "learner.divergence_limit" in detail["message"]
    assert torch.isfinite(learner.H[1]).all() and torch.isfinite(learner.K[1]).all()
    assert status[0] in ("ok", "not_converged")
    assert float(_max_abs(learner.K, truth.K)[0]) < 0.05      # the every_step bias, SPEC 6


def test_unstable_plant_with_long_first_iteration_is_diverged():
    """Open loop unstable (eigenvalue 1.1) under K^0 = 0 for 400 steps: the signals grow ~1e16
    times within iteration 1; flagged, with the initial H and K kept."""
    config = resolve_config({
        "plant": {"kind": "state_space", "A": [[1.1, 0.2], [0.0, 0.9]], "B": [[0.0], [1.0]],
                  "C": [[1.0, 0.0]]},
        "reference": {"kind": "sinusoid", "freq_hz": 5.0, "T": 0.01},
        "cost": {"Q": 1.0, "R": 0.1, "gamma": 0.8},
        "learner": {"samples": 400, "max_iterations": 5,
                    "exploration": {"schedule": "window_start", "signal": "gaussian", "scale": 0.5,
                                    "segment": 0}},     # one behaviour trajectory of 400 rows
    })
    learner, _ = _learn(config)
    detail = learner.status_details()[0]
    assert detail["status"] == "diverged" and detail["iteration"] == 1
    assert "the initial ones" in detail["message"]
    assert torch.equal(learner.K, torch.zeros_like(learner.K))


def test_zero_probing_is_rank_deficient():
    """No probing, x0 = 0, K^0 = 0: u and y stay zero; only w is excited. K is undetermined.
    (A config is refused before learning, tests/learning/test_excitation.py; the library's own
    Probing is not, and the status still says why.)"""
    from torch_msql.learning.probing import Probing
    config = _config(learner__exploration={"signal": "none"})
    problem = build_problem(config)
    learner = build_learner(config, problem, probing=Probing("none", 0.0, 1, 1, seed=0))
    while not learner.done:
        learner.step()
    detail = learner.status_details()[0]
    assert detail["status"] == "rank_deficient"
    assert detail["rank"] < detail["features"] == 28
    assert "learner.exploration.scale" in detail["message"] and "u(k)" in detail["message"]
    assert torch.isfinite(learner.H).all() and torch.isfinite(learner.K).all()


def test_cond_limit_flags_ill_conditioned():
    learner, truth = _learn(_config(learner__cond_limit=10.0))
    detail = learner.status_details()[0]
    assert detail["status"] == "ill_conditioned" and detail["cond"] > 10.0
    assert "learner.cond_limit" in detail["message"]


def test_iteration_limit_is_not_converged_with_last_dH():
    learner, _ = _learn(_config(learner__max_iterations=2))
    detail = learner.status_details()[0]
    assert detail["status"] == "not_converged" and detail["last_dH"] > 0
    assert "learner.max_iterations" in detail["message"]


def _two_harmonics(a1=0.3, a2=0.7, r1=1.0, r2=0.5):
    rot = lambda a: [[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]]  # noqa: E731
    A, B = rot(a1), rot(a2)
    F = [A[0] + [0.0, 0.0], A[1] + [0.0, 0.0], [0.0, 0.0] + B[0], [0.0, 0.0] + B[1]]
    return {"kind": "exosystem", "F": F, "w0": [0.0, r1, 0.0, r2], "Cr": [[1.0, 0.0, 1.0, 0.0]]}


def test_two_harmonics_undetermined_direction_and_K_matches_K_star():
    """q = 4: w1^2 + w2^2 = r1^2 and w3^2 + w4^2 = r2^2 on all data, so one direction of H is
    undetermined. It is reported, removed (minimum norm), and K still converges to K*."""
    r1, r2 = 1.0, 0.5
    config = _config(reference=_two_harmonics(r1=r1, r2=r2), learner__samples=60)
    learner, truth = _learn(config)
    detail = learner.status_details()[0]
    assert detail["status"] == "ok" and detail["undetermined"] == 1
    assert float(_max_abs(learner.K, truth.K)) < 1e-8
    # the reported direction is the exosystem's relation r2^2 (w1^2 + w2^2) - r1^2 (w3^2 + w4^2)
    l = learner.problem.nz
    i, k = torch.triu_indices(l, l)
    expected = torch.zeros(num_features(l), dtype=torch.float64)
    w = l - 1 - 4                                   # index of w1(k-N) in z
    for c, coef in zip(range(4), (r2**2, r2**2, -r1**2, -r1**2)):
        expected[(i == w + c) & (k == w + c)] = coef
    basis = learner.monitor.basis[0]
    v = basis[:, basis.abs().sum(0) > 0][:, 0]
    cos = float((v @ expected).abs() / (v.norm() * expected.norm()))
    assert cos > 1 - 1e-8
    labels = z_labels(1, 1, 4, 2)
    assert describe_direction(expected, labels) == detail["undetermined_directions"][0]
    # H differs from H* only along that direction
    H_det = learner.monitor.determined_error(learner.H, truth.H)
    assert float(H_det) < 1e-9 < 1e-3 < float(_max_abs(learner.H, truth.H))


def test_statuses_are_known_and_summary_lists_flagged(tmp_path):
    config = _config(plant__Ro=[45.0, 55.0], learner__max_iterations=2)
    result = train.run_experiment(config, tmp_path / "run", echo=False)
    assert set(result["status"]) <= set(STATUSES)
    from torch_msql.run.summary import format_summary
    text = format_summary(result, tmp_path / "run")
    assert "episode 0: not_converged: not converged in 2 iterations" in text


class _Flagged(IterativeLearner):
    """A learner whose own flags are given: the verdicts' effect on its status, alone."""

    def __init__(self, converged):
        self.converged = torch.tensor(converged)
        self.failed = torch.zeros_like(self.converged)

    def status_flags(self):
        return {Status.NOT_CONVERGED: ~self.converged}

    step = state_dict = load_state_dict = None


def _judged(learner, *args, **kwargs):
    failed, notes = evaluation_verdicts(*args, **kwargs)
    details = learner.status_details(verdict=failed)
    for d in details:
        d["message"] = "converged" if d["status"] == "ok" else "x"
    return add_verdict_notes(details, failed, notes, learner.status())


def test_unstable_evaluation_is_never_ok():
    out = _judged(_Flagged([True, False, True]), [None, math.inf, 0.5], 1e6)
    assert [d["status"] for d in out] == ["diverged", "not_converged", "ok"]
    assert "does not stabilize" in out[0]["message"] and "does not stabilize" in out[1]["message"]


def test_unstable_closed_loop_is_never_ok_but_an_unstable_optimum_is_not_blamed():
    """Radius >= 1 where K*'s is below 1 demotes an ok episode (a slowly growing loop passes the
    RMS limit over a short rollout); an evaluation that K* blows up too keeps its status."""
    out = _judged(_Flagged([True, True, True]), [0.5, math.inf, 0.5], 1e6,
                  tracking_rms_star=[0.5, 1e80, 0.5], radius=[1.02, 1.1, 0.9], radius_star=[0.95, 1.1, 0.9])
    assert [d["status"] for d in out] == ["diverged", "ok", "ok"]
    assert "spectral radius 1.02" in out[0]["message"]
    assert "grows under K* as well" in out[1]["message"]


def test_evaluation_limit_of_a_learner_without_monitor_is_the_reference_amplitude():
    """For BPTT and the critic the limit is divergence_limit times the reference's amplitude (the
    paper's sine has r[0] = 0 but amplitude 1; taking r[0] made the limit 1e-302 and every such
    run diverged), so a good BPTT run ends ok."""
    from torch_msql.learning.verdicts import DIVERGENCE_LIMIT, evaluation_limits
    config = _config(learner__method="bptt", reference__amplitude=3.0)
    problem = build_problem(config)
    learner = build_learner(config, problem)
    assert evaluation_limits(learner, problem) == pytest.approx([DIVERGENCE_LIMIT * 3.0], rel=1e-12)


def test_unstable_optimum_learned_exactly_is_ok(tmp_path):
    """configs/hybrid_unstable.yaml at gamma 0.009: K* has closed-loop radius 1.1 (the discount
    only asks sqrt(gamma) 1.1 < 1), so the evaluation rollout grows under K* too; a run that
    learns K* must still end ok (it was reported diverged)."""
    from pathlib import Path
    from torch_msql.run.config import apply_overrides, load_config
    config = apply_overrides(load_config(Path(__file__).resolve().parents[2] / "configs" / "hybrid_unstable.yaml"),
                             {"cost.gamma": 0.009, "logging.tensorboard": False})
    result = train.run_experiment(config, tmp_path / "run", echo=False)
    assert result["closed_loop_radius"]["optimal"][0] > 1.0
    assert max(abs(a - b) for a, b in zip(result["K"][0][0], result["K_star"][0][0])) < 1e-8
    assert result["status"] == ["ok"]
    assert "grows under K* as well" in result["status_detail"][0]["message"]


@pytest.mark.parametrize("name", ["paper.yaml", "ro_sweep.yaml"])
def test_shipped_configs_ok(name):
    from pathlib import Path
    from torch_msql.run.config import load_config
    config = load_config(Path(__file__).resolve().parents[2] / "configs" / name)
    config["learner"]["max_iterations"] = 6
    learner, truth = _learn(config)
    assert set(learner.status()) == {"ok"}
    assert float(_max_abs(learner.K, truth.K).max()) < 1e-8


def test_status_enum_is_str_valued_ordered_and_has_one_template_each():
    assert Status.OK == "ok" and json.dumps([Status.GUARD_TRIPPED]) == '["guard_tripped"]'
    assert set(MESSAGES) == set(Status) and len(STATUSES) == len(Status)
    assert {"guard_tripped", "not_admissible", "precision_limited"} <= set(STATUSES)
    # precedence: the first declared flag that is set wins, OK where none is
    flags = {Status.NOT_CONVERGED: torch.tensor([True, True, False]),
             Status.DIVERGED: torch.tensor([True, False, False])}
    assert resolve(3, flags) == [Status.DIVERGED, Status.NOT_CONVERGED, Status.OK]
    assert worst(Status.RANK_DEFICIENT, Status.DIVERGED) == Status.DIVERGED
    assert worst(Status.NOT_CONVERGED, Status.RANK_DEFICIENT) == Status.RANK_DEFICIENT
    for status in Status:       # every template fills from the common fields
        text = message(status, iteration=3, detail="d", advice="a", dtype="float32", cond="1e9",
                       cond_limit="1e12")
        assert text and "{" not in text


def test_every_status_a_learner_can_emit_is_in_the_enum():
    """Scan the package for status values: string literals compared with or assigned to a
    status, ``Status.NAME`` references, and the statuses the docs of each learner promise."""
    import re
    from pathlib import Path
    root = Path(__file__).resolve().parents[2] / "torch_msql"
    literal = re.compile(r"""(?:status\b[^\n=]*(?:==|!=|=)\s*|\[["']status["']\]\s*=\s*|return\s*\[\s*)"""
                         r"""["']([a-z_]+)["']""")
    member = re.compile(r"\bStatus\.([A-Z_]+)\b")
    seen_literals, seen_members = set(), set()
    for path in root.rglob("*.py"):
        text = path.read_text()
        seen_literals |= set(literal.findall(text))
        seen_members |= set(member.findall(text))
    assert seen_members and seen_members <= set(Status.__members__)
    assert seen_literals <= set(STATUSES), seen_literals - set(STATUSES)
    # and the ones the learners emit by themselves, exercised
    from torch_msql.learning.policy_iteration import PolicyIteration
    from torch_msql.learning.guard import Guard
    assert "Status.NOT_ADMISSIBLE" in Path(__import__("inspect").getsourcefile(PolicyIteration)).read_text()
    assert "Status.GUARD_TRIPPED" in Path(__import__("inspect").getsourcefile(Guard)).read_text()


@pytest.mark.parametrize("method", ["bptt", "critic"])
def test_unstable_evaluation_is_flagged_for_every_learner(tmp_path, monkeypatch, method):
    """A learner without an episode monitor that ends 'converged' with a gain that blows up the
    noise-free evaluation must be reported diverged, not ok (it used to be ok)."""
    from torch_msql.learning.base import IterationInfo
    from torch_msql.system.evaluation import closed_loop_radius
    config = _config(learner__method=method, learner__max_iterations=1)
    config["learner"]["critic"]["epochs"] = 1
    problem = build_problem(config)
    bad = torch.full((1, 1, problem.nzp), -50.0, dtype=torch.float64)
    assert float(closed_loop_radius(problem, bad)[0]) > 1.0           # truly destabilizing

    def step(self):
        self.K = bad.clone()
        self.converged = torch.ones_like(self.converged)
        self.iteration += 1
        self.iterations += 1
        nan = torch.full((1,), math.nan, dtype=torch.float64)
        self.last = IterationInfo(self.iteration, 1, nan, torch.tensor([problem.nz]), nan, torch.tensor([True]))
        return self.last

    cls = type(build_learner(config, problem))
    monkeypatch.setattr(cls, "step", step)
    result = train.run_experiment(config, tmp_path / "run", echo=False)
    assert result["status"] == ["diverged"], (result["evaluation"], result["status_detail"][0]["message"])
    assert "does not stabilize the noise-free evaluation" in result["status_detail"][0]["message"]
