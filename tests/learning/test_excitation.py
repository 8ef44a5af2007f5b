"""The excitation check before learning: probing that cannot determine K is refused (exit 2)."""

import math

import pytest
import torch
import yaml

import torch_msql as tm
from torch_msql.errors import ConfigError
from torch_msql.learning.excitation import probing_rank
from torch_msql.run.build import build_learner, build_problem
from torch_msql.run.config import apply_overrides, resolve_config

PAPER = {"plant": {"kind": "ups_inverter"}, "cost": {"gamma": 0.009},
         "learner": {"exploration": {"signal": "paper", "scale": 0.001}},
         "logging": {"tensorboard": False, "progress": "never"}}


def _build(config):
    return build_learner(config, build_problem(config))


@pytest.mark.parametrize("change, key", [
    ({"learner.exploration.signal": "none"}, "learner.exploration.signal: none"),
    ({"learner.exploration.scale": 0.0}, "learner.exploration.scale: 0"),
])
def test_no_probing_is_refused(change, key):
    """x0 = 0 and no probing: every action is -K zp; nothing can determine Huu."""
    config = apply_overrides(resolve_config(PAPER), change)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")) as err:
        _build(config)
    assert "Huu" in str(err.value) and "\n" not in str(err.value)


def test_no_probing_exits_2_and_writes_nothing(tmp_path, capsys):
    from torch_msql.run.train_command import main
    path = tmp_path / "none.yaml"
    path.write_text(yaml.safe_dump(apply_overrides(resolve_config(PAPER),
                                                   {"learner.exploration.signal": "none"})))
    run_dir = tmp_path / "run"
    assert main(["--config", str(path), "--run-dir", str(run_dir)]) == 2
    assert not run_dir.exists() or not any(run_dir.iterdir())
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "learner.exploration.signal" in err


def test_four_harmonics_excite_a_window_of_seven_but_not_of_eight():
    """Eq. 47 is four harmonics, persistently exciting of order 8: the N + 1 = 9 inputs of a
    window N = 8 obey its recurrence under K^0 = 0. Gaussian probing excites every order, and a
    nonzero initial gain breaks the recurrence, so neither is refused."""
    base = resolve_config(PAPER)
    exo = build_problem(base).exo
    for window, expected in ((7, 8), (8, 8)):
        _, alone, _ = probing_rank(tm.Probing("paper", 1.0, 1, 1, seed=0), exo, window, 100)
        assert int(alone) == expected
    _build(apply_overrides(base, {"learner.window": 7, "learner.samples": 200}))
    with pytest.raises(ConfigError, match=r"order 8 per input only.*N \+ 1 = 9"):
        _build(apply_overrides(base, {"learner.window": 8, "learner.samples": 200}))
    _build(apply_overrides(base, {"learner.window": 8, "learner.samples": 200,
                                  "learner.exploration.signal": "gaussian"}))
    _build(apply_overrides(base, {"learner.window": 8, "learner.samples": 200,
                                  "learner.initial_gain": [[0.01] * 18]}))


def test_probing_that_the_reference_generates_is_refused():
    """A reference generator of order 8 holding eq. 47's four harmonics: over the window the
    probing is then a linear function of w[k-N], and cannot be told from the reference."""
    blocks = torch.zeros(8, 8, dtype=torch.float64)
    for i, freq in enumerate((1.0, 2.0, 8.0, 6.0)):
        c, s = math.cos(freq), math.sin(freq)
        blocks[2 * i:2 * i + 2, 2 * i:2 * i + 2] = torch.tensor([[c, s], [-s, c]], dtype=torch.float64)
    config = resolve_config({
        "plant": {"kind": "state_space", "A": [[0.5, 0.2], [0.0, 0.3]], "B": [[0.0], [1.0]],
                  "C": [[1.0, 0.0]]},
        "reference": {"kind": "exosystem", "F": blocks.tolist(), "w0": [1.0] * 8, "Cr": [[1.0] + [0.0] * 7]},
        "cost": {"gamma": 0.8}, "learner": {"samples": 150,
                                            "exploration": {"signal": "paper", "scale": 0.01}}})
    with pytest.raises(ConfigError, match="linear function of the reference"):
        _build(config)
    _build(apply_overrides(config, {"learner.exploration.signal": "gaussian"}))
    joint, alone, reference = probing_rank(tm.Probing("paper", 1.0, 1, 1, seed=0),
                                           build_problem(config).exo, 2, 100)
    assert (int(alone), int(reference), int(joint)) == (3, 8, 8)
