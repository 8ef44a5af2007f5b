"""Property tests: random configs and random small stable and unstable plants through the CLI.

Whatever comes in, ``train.main`` either exits 0 with finite H and K and a known status per
episode, or exits 2 with exactly one line; never a traceback (exit 1), never NaN called ok.
Derandomized (same examples every run) and bounded: max_examples and a per-example deadline.
"""

import contextlib
import copy
import io
import json
import math
import tempfile
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torch_msql.run import train_command as train
from torch_msql.learning.status import STATUSES

pytestmark = pytest.mark.slow

FUZZ = settings(max_examples=30, deadline=timedelta(seconds=10), derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow])


def _run(config) -> tuple[int, list[str], dict | None]:
    """main() on a config (a dict, or raw YAML text) in a scratch folder."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cfg.yaml"
        path.write_text(config if isinstance(config, str) else yaml.safe_dump(config))
        err, out = io.StringIO(), io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            rc = train.main(["--config", str(path), "--run-dir", str(Path(tmp) / "run")])
        result_path = Path(tmp) / "run" / "result.json"
        result = json.loads(result_path.read_text()) if result_path.exists() else None
        return rc, err.getvalue().strip().splitlines(), result


def _finite(values) -> bool:
    if isinstance(values, list):
        return all(_finite(v) for v in values)
    return values is not None and math.isfinite(values)


def _check_outcome(rc, err, result):
    assert rc in (0, 2), f"exit {rc}: {err}"
    assert not any("Traceback" in line for line in err), err
    if rc == 2:
        assert len(err) == 1 and err[0].startswith("error: "), err
        assert result is None, "a rejected config wrote a result"
        return
    assert result is not None and result["run_state"] == "completed"
    assert _finite(result["H"]) and _finite(result["K"]), "non-finite H or K reported"
    assert len(result["status"]) == result["episodes"]
    for b, status in enumerate(result["status"]):
        assert status in STATUSES
        assert result["status_detail"][b]["message"]
        if status == "ok":
            assert _finite(result["H_error"][b]) and _finite(result["K_error"][b])
            assert _finite(result["evaluation"]["tracking_rms"][b])


@st.composite
def plant_configs(draw):
    """A random plant (n <= 3, m <= 2, p <= 2, spectral radius 0.2..1.4) and random settings."""
    n, m, p = draw(st.integers(1, 3)), draw(st.integers(1, 2)), draw(st.integers(1, 2))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    A = rng.standard_normal((n, n))
    radius = draw(st.sampled_from([0.6, 0.95, 1.05, 0.2, 1.4]))
    A *= radius / max(np.abs(np.linalg.eigvals(A)).max(), 1e-12)
    B = rng.standard_normal((n, m))
    C = rng.standard_normal((p, n))
    angle = draw(st.sampled_from([0.7, 0.1, 0.0, math.pi]))
    F = [[math.cos(angle), math.sin(angle)], [-math.sin(angle), math.cos(angle)]]
    if p == 1 and draw(st.booleans()):
        reference = {"kind": "sinusoid", "freq_hz": draw(st.sampled_from([5.0, 1.0, 0.0])),
                     "amplitude": draw(st.sampled_from([1.0, 100.0, 0.0])), "T": 0.01}
    else:
        reference = {"kind": "exosystem", "F": F, "w0": [0.0, 1.0],
                     "Cr": rng.standard_normal((p, 2)).tolist()}
    window = draw(st.sampled_from([min(n, 2), 1, 3 if n == 1 else 2]))   # first: >= the obs. index
    l = (m + p) * window + 2 + m
    nf = l * (l + 1) // 2
    return {
        "name": "fuzz",
        "seed": draw(st.integers(0, 3)),
        "plant": {"kind": "state_space", "A": A.tolist(), "B": B.tolist(), "C": C.tolist(),
                  **({"x0": rng.standard_normal(n).tolist()} if draw(st.booleans()) else {})},
        "reference": reference,
        "cost": {"Q": draw(st.sampled_from([1.0, 10.0, 1e-3])), "R": draw(st.sampled_from([0.1, 1.0, 1e-3])),
                 "gamma": draw(st.sampled_from([0.5, 0.9, 0.05, 0.99]))},
        "learner": {
            "window": window, "beta": draw(st.sampled_from([4.0, 1.0, 0.0])),
            "samples": nf + draw(st.sampled_from([10, 0, -1])),
            "max_iterations": draw(st.sampled_from([8, 3, 1])) if l <= 9 else 2,   # time bound
            "exploration": {"schedule": draw(st.sampled_from(["window_start", "every_step"])),
                            "signal": draw(st.sampled_from(["gaussian", "paper", "none"])),
                            "scale": draw(st.sampled_from([0.5, 1e-3, 0.0]))},
        },
        "noise": {"measurement": draw(st.sampled_from([0.0, 1e-3])),
                  "process": draw(st.sampled_from([0.0, 1e-3]))},
        "evaluation": {"steps": 50},
        "logging": {"tensorboard": False},
    }


@settings(FUZZ, max_examples=40)
@given(plant_configs())
def test_random_plants(config):
    _check_outcome(*_run(config))


BASE = {
    "name": "fuzz",
    "plant": {"kind": "ups_inverter", "Ro": [45.0, 55.0]},
    "reference": {"kind": "sinusoid", "freq_hz": 50.0},
    "cost": {"Q": 0.1, "R": 0.001, "gamma": 0.009},
    "learner": {"samples": 30, "max_iterations": 4,
                "exploration": {"schedule": "window_start", "signal": "paper", "scale": 0.001}},
    "noise": {"measurement": 0.0},
    "evaluation": {"steps": 50},
    "logging": {"tensorboard": False},
}


def _leaves(node, prefix=()):
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, prefix + (k,))
    else:
        yield prefix


NUMERIC_LEAVES = [("plant", "Ro"), ("reference", "freq_hz"), ("cost", "Q"), ("cost", "R"),
                  ("cost", "gamma"), ("learner", "samples"), ("learner", "max_iterations"),
                  ("learner", "exploration", "scale"), ("noise", "measurement"), ("learner", "beta")]
ODD_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-3, 3), st.sampled_from([0.0, -1.0, 1e308, float("nan"),
                                                                   float("inf"), 1e-300, 2.5]),
    st.text(max_size=5), st.lists(st.floats(allow_nan=True), max_size=3),
    st.lists(st.lists(st.integers(-2, 2), max_size=3), max_size=3),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)


def _scaled(value, factor):
    if isinstance(value, list):
        return [_scaled(v, factor) for v in value]
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        out = value * factor
        return int(out) if isinstance(value, int) and math.isfinite(out) else out
    return value


MUTATION = st.one_of(
    st.tuples(st.sampled_from(NUMERIC_LEAVES), st.sampled_from([0, -1, 1e-6, 0.5, 2, 1e6]),
              st.just("scale")),
    st.tuples(st.sampled_from(list(_leaves(BASE)) + [("learner", "cond_limit"), ("plant", "x0"),
                                                    ("nonsense",), ("learner", "windw")]),
              ODD_VALUES, st.just("set")),
)


@FUZZ
@given(st.lists(MUTATION, min_size=1, max_size=2))
def test_random_mutations(changes):
    config = copy.deepcopy(BASE)
    for path, value, how in changes:
        node = config
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = _scaled(node.get(path[-1]), value) if how == "scale" else value
    _check_outcome(*_run(config))


@settings(max_examples=20, deadline=timedelta(seconds=10), derandomize=True, database=None)
@given(st.text(max_size=60))
def test_random_yaml_text(text):
    _check_outcome(*_run(text))
