"""Typed settings filled from the config schema, and the learner registry behind learner.method."""

import dataclasses

import pytest

from torch_msql.baselines.bptt import BPTTSettings
from torch_msql.learning.guard import GuardSettings
from torch_msql.learning.value_iteration import LearnerSettings
from torch_msql.run import build
from torch_msql.run.config import METHODS, SCHEMA, apply_overrides, resolve_config

# the schema's defaults everywhere (the plant kind with defaults of its own)
DEFAULTS = resolve_config({"plant": {"kind": "ups_inverter"}})


def _critic_settings_class():
    from torch_msql.baselines.critic import CriticSettings
    return CriticSettings


@pytest.mark.parametrize("cls, fill", [
    (LearnerSettings, build.learner_settings),
    (GuardSettings, build.guard_settings),
    (BPTTSettings, build.bptt_settings),
    (None, build.critic_settings),
])
def test_every_settings_default_is_the_schema_default(cls, fill):
    """A library user's ``Settings()`` and a config run with no learner keys agree field by field."""
    cls = cls or _critic_settings_class()
    from_schema = fill(DEFAULTS)
    assert type(from_schema) is cls
    for f in dataclasses.fields(cls):
        assert getattr(from_schema, f.name) == getattr(cls(), f.name), f"{cls.__name__}.{f.name}"


def test_the_actor_network_takes_the_settings_defaults():
    from torch_msql.baselines.critic import ActorCritic
    settings = _critic_settings_class()()
    module = ActorCritic(1, 5, 1)
    for key in ("hidden", "activation", "linear_actor", "actor_hidden", "critic_lr", "actor_lr", "actor_start"):
        assert module.hparams[key] == getattr(settings, key), key


def test_settings_follow_the_config():
    config = apply_overrides(DEFAULTS, {"learner.bptt.tol": 1e-5, "learner.tol": 1e-7, "seed": 3,
                                        "learner.critic.hidden": [8, 4], "learner.exploration.lead": 3})
    assert build.bptt_settings(config).tol == 1e-5              # its own section comes first
    assert build.learner_settings(config).tol == 1e-7 and build.learner_settings(config).lead == 3
    critic = build.critic_settings(config)
    assert critic.hidden == (8, 4) and critic.seed == 3


def test_a_field_without_a_config_key_is_an_error():
    @dataclasses.dataclass
    class Odd:
        beta: float = 4.0
        nowhere: int = 1

    with pytest.raises(KeyError, match="Odd.nowhere"):
        build.settings_from(Odd, DEFAULTS["learner"])
    assert build.settings_from(Odd, DEFAULTS["learner"], nowhere=2) == Odd(4.0, 2)


def test_the_registry_supplies_the_methods_and_their_reference_text():
    assert METHODS == tuple(build.LEARNERS)
    assert METHODS[:5] == ("value_iteration", "policy_iteration", "identify", "critic", "bptt")
    method = SCHEMA.fields["learner"].fields["method"]
    assert method.choices == METHODS
    for name, entry in build.LEARNERS.items():
        assert f"{name} ({entry.doc})" in method.doc
