"""The actor-critic baseline (method critic): its Lightning module, its training, its CLI run.

The MLP critic is not expected to reach K*; what is checked against an independent truth is
the machinery around it: an exact quadratic critic (H*, from the Riccati solution) must give the
actor K*, and the quadratic part of a quadratic critic must be its kernel.
"""

import json

import pytest
import torch
import yaml

import torch_msql as tm
from conftest import max_abs
from torch_msql.run.config import resolve_config
from torch_msql.baselines.critic import ActorCritic, CriticLearner, CriticSettings
from torch_msql.errors import ConfigError
from torch_msql.learning.features import quadratic_form
from torch_msql.run.experiment import run_experiment

TINY = dict(samples=64, max_iterations=2, epochs=20, replay=1, hidden=(16, 16))


def _batch(episodes=2, rows=24, l=7, seed=0):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(rows, episodes, l, generator=g, dtype=torch.float64)
    Y = torch.randn(rows, episodes, generator=g, dtype=torch.float64).abs()
    return z, Y


@pytest.mark.parametrize("linear_actor", [True, False])
def test_training_step_gives_a_finite_loss_with_gradients(linear_actor):
    module = ActorCritic(2, 6, 1, hidden=(16, 16), linear_actor=linear_actor).double()
    z, Y = _batch()
    module.set_scales(z.transpose(0, 1), Y.transpose(0, 1))
    if linear_actor:        # a nonzero gain, so that the actor's gradient is generic
        module.gain_param.data.normal_(generator=torch.Generator().manual_seed(1))
    loss = module.training_step((z, Y), 0)
    assert loss.dim() == 0 and torch.isfinite(loss)
    loss.backward()
    params = list(module.critic.parameters()) + module.actor_parameters()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in params)
    assert all(p.grad.abs().sum() > 0 for p in params[-1:] + params[:1])


class QuadraticCritic(ActorCritic):
    """The exact Q-function z' H z in place of the MLP (for checking the actor and H)."""

    def __init__(self, H, **kw):
        super().__init__(H.shape[0], H.shape[-1] - 1, 1, **kw)
        self.register_buffer("H", H)

    def forward(self, z, detach=False):
        return quadratic_form(self.H, z)


def test_actor_on_the_exact_critic_finds_k_star(paper_problem):
    truth = paper_problem.ground_truth()
    module = QuadraticCritic(truth.H).double()
    z, _ = _batch(episodes=1, rows=64, seed=3)
    # the actor's objective is what training_step minimizes; any optimizer will do for the check
    optimizer = torch.optim.LBFGS(module.actor_parameters(), max_iter=100, line_search_fn="strong_wolfe",
                                  tolerance_grad=1e-15, tolerance_change=1e-20)

    def closure():
        optimizer.zero_grad()
        objective = module.losses(z.transpose(0, 1), torch.zeros(1, 64, dtype=torch.float64))[1].sum()
        objective.backward()
        return objective
    optimizer.step(closure)
    assert max_abs(module.gain(), truth.K).item() < 1e-6


def test_quadratic_part_of_a_quadratic_critic_is_its_kernel(paper_problem):
    H = paper_problem.ground_truth().H
    assert torch.allclose(QuadraticCritic(H).double().quadratic_part(), H, rtol=1e-10, atol=1e-14)


def test_mlp_actor_gain_is_its_linearization():
    module = ActorCritic(2, 6, 1, linear_actor=False).double()
    with torch.no_grad():
        for W in module.actor_net.weights:
            W.normal_(generator=torch.Generator().manual_seed(2))
    eps = 1e-6
    basis = torch.eye(6, dtype=torch.float64).expand(2, 6, 6)         # (batch, direction, nzp)
    fd = (module.act(eps * basis) - module.act(-eps * basis)) / (2 * eps)   # (batch, 6, m)
    assert torch.allclose(module.gain(), -fd.transpose(1, 2), atol=1e-8)


def test_critic_trains_its_loss_decreases_and_it_is_deterministic(paper_problem, tmp_path):
    def learner():
        probing = tm.Probing("gaussian", 0.5, 1, 1, seed=0)
        return CriticLearner(paper_problem, CriticSettings(**TINY), probing,
                             truth=paper_problem.ground_truth())

    a = learner()
    a.attach_run_dir(tmp_path)
    while not a.done:
        a.step()
    for losses in a.losses:                 # every fit lowers the critic's error on its rows
        assert losses["train"][0] < losses["train_before"][0]
    assert torch.isfinite(a.K).all() and torch.isfinite(a.H).all()
    assert a.transitions.item() > 0 and a.status()[0] in ("ok", "not_converged")
    b = learner()
    while not b.done:
        b.step()
    assert torch.equal(a.K, b.K) and torch.equal(a.H, b.H)   # seeded, deterministic=True
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    events = EventAccumulator(str(tmp_path / "lightning"))
    events.Reload()
    tags = events.Tags()["scalars"]
    for tag in ("train/critic_loss", "val/critic_loss", "iteration/gain_error", "iteration/cost_ratio"):
        assert tag in tags


@pytest.mark.slow
def test_critic_cli_run(tmp_path, monkeypatch):
    raw = yaml.safe_load(open("configs/critic.yaml"))
    raw["learner"].update(samples=64, max_iterations=2)
    raw["learner"]["critic"].update(epochs=10, hidden=[8])
    config = resolve_config(raw)
    monkeypatch.chdir(tmp_path)
    run_experiment(config, tmp_path / "run", echo=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]      # nothing beside the run
    result = json.loads((tmp_path / "run" / "result.json").read_text())
    assert result["method"] == "critic" and result["iterations"] == [2]
    assert all(v is not None for row in result["H"][0] for v in row)
    assert len(result["critic"]["losses"]) == 2
    assert (tmp_path / "run" / "lightning").is_dir()


@pytest.mark.parametrize("change, key", [
    ({"critic": {"hidden": [0]}}, "learner.critic.hidden[0]"),
    ({"critic": {"accelerator": "tpu"}}, "learner.critic.accelerator"),
    ({"bptt": {"optimizer": "sgd"}}, "learner.bptt.optimizer"),
    ({"exploration": {"schedule": "bursts"}}, "learner.exploration.schedule"),
])
def test_bad_settings_name_their_key(change, key, paper_problem):
    from torch_msql.run.build import build_learner, build_problem
    raw = yaml.safe_load(open("configs/critic.yaml"))
    for section, values in change.items():
        raw["learner"].setdefault(section, {}).update(values)
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        config = resolve_config(raw)
        build_learner(config, build_problem(config))


def test_critic_resumes_from_a_checkpointed_state_dict(paper_problem, tmp_path):
    def learner():
        return CriticLearner(paper_problem, CriticSettings(**dict(TINY, max_iterations=3, replay=2)),
                             tm.Probing("gaussian", 0.5, 1, 1, seed=0))

    straight = learner()
    while not straight.done:
        straight.step()
    first = learner()
    first.step(), first.step()
    torch.save(first.state_dict(), tmp_path / "sd.pt")
    resumed = learner()
    resumed.load_state_dict(torch.load(tmp_path / "sd.pt", weights_only=True))   # as checkpoint.py
    resumed.step()
    assert torch.equal(resumed.K, straight.K) and torch.equal(resumed.H, straight.H)
    assert resumed.transitions.tolist() == straight.transitions.tolist()
