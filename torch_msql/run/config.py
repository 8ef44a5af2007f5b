"""The config file: schema, defaults and validation of every key, at the boundary, once.

:func:`load_config` reads YAML with the safe loader and returns the resolved config (a plain
dict with every default filled in), or raises :class:`ConfigError` naming the key and the fix.
Checks that need the plant (observability, stability, the ARE) live in :mod:`.build`.
"""

from __future__ import annotations

import copy
import difflib
import math
from pathlib import Path
from typing import Any

import yaml

from ..errors import ConfigError
from ..system.servo import FORMULATIONS
from .build import LEARNERS
from .fields import (POS, REQUIRED, Field, Section, _type_name, as_bool, as_float, as_int, as_mapping,
                     as_matrix_or_batch, as_number_or_list, as_number_or_matrix, as_reuse, as_sizes, as_str,
                     as_vector_or_batch, as_weight, optional)
from .plant_kinds import PLANT_KINDS, model_kinds

__all__ = ["load_config", "resolve_config", "apply_overrides", "parse_override", "SCHEMA",
           "describe_schema", "METHODS"]

# learner.method's choices: the registered learners (run.build.LEARNERS, so build must not import
# this module). value_iteration: eq. 28-30; policy_iteration: Algorithm 1 from one-step data;
# identify: ARX identification, then the same ARE; critic: MLP actor-critic (Lightning) on the
# same data; bptt: gradient descent through the model; hybrid: value iteration until the data
# show the gain is admissible, then policy iteration.
METHODS = tuple(LEARNERS)
SCHEMA = Section(doc="top level", fields={
    "name": Field(as_str, "run", "run name; the run folder is runs/<name>-<time>"),
    "seed": Field(as_int, 0, "seed of every random draw (probing noise)"),
    "device": Field(as_str, "cpu", "where tensors live", choices=("cpu", "cuda", "auto")),
    "dtype": Field(as_str, "float64", "floating point type", choices=("float64", "float32")),
    "threads": Field(as_int, 1, "intra-op CPU threads (torch.set_num_threads) set at start-up; 0: torch's own "
                     "default. 1 was measured fastest for these small matrices (benchmarks/bench_threads.py)",
                     bounds=(0, 1024, False, False)),
    "plant": Section(doc="the unknown plant", fields={
        "kind": Field(as_str, "state_space", "how the plant is given (gymnasium, python: a plant without "
                      "a model, seen through reset/step)", choices=tuple(PLANT_KINDS)),
    }, kinds={name: kind.fields for name, kind in PLANT_KINDS.items()}),
    "reference": Section(doc="the reference generator (exosystem)", fields={
        "kind": Field(as_str, "sinusoid", "how the reference is given", choices=("exosystem", "sinusoid")),
    }, kinds={
        "exosystem": {
            "F": Field(as_matrix_or_batch, doc="F (q, q), or a list"),
            "w0": Field(as_vector_or_batch, doc="w[0] (q,), or a list"),
            "Cr": Field(as_matrix_or_batch, doc="Cr (p, q), or a list"),
        },
        "sinusoid": {
            "freq_hz": Field(as_number_or_list, 50.0, "frequency, Hz", bounds=(0.0, math.inf, False, True)),
            "amplitude": Field(as_number_or_list, 1.0, "amplitude (w0 = amplitude [sin phase, cos phase])"),
            "phase": Field(as_number_or_list, 0.0, "phase, rad"),
            "T": Field(optional(as_float), None, "sampling period, s (default: the plant's T)", bounds=POS),
        },
    }),
    "cost": Section(doc="utility e'Qe + u'Ru and discount", fields={
        "Q": Field(as_weight, 0.1, "tracking-error weight: positive scalar or SPD (p, p) matrix"),
        "R": Field(as_weight, 0.001, "input weight: positive scalar or SPD (m, m) matrix"),
        "gamma": Field(as_number_or_list, 0.009, "discount in (0, 1]; a list gives one episode per value",
                       bounds=(0.0, 1.0, True, False)),
        "formulation": Field(as_str, "lqt", "lqt: the paper's discounted tracking cost (keeps a steady-state "
                             "error); servo: the internal-model error system, cost e'Qe + v'Rv on the filtered "
                             "input v = phi(q) u, exact asymptotic tracking, gamma 1 allowed", choices=FORMULATIONS),
    }),
    "learner": Section(doc="the learning algorithm", fields={
        "method": Field(as_str, "value_iteration", "learning algorithm: " + ", ".join(
                        f"{name} ({entry.doc})" for name, entry in LEARNERS.items()), choices=METHODS),
        "window": Field(optional(as_int), None, "N, the input/output window (>= observability index); null: "
                        "the model's observability index (the error system's under servo), at least 2; 2 "
                        "where there is no model", bounds=(1, math.inf, False, True)),
        "beta": Field(as_float, 4.0, "step-size rule N_j = 1 + floor(beta sqrt(j)); 0: one-step VI",
                      bounds=(0.0, math.inf, False, True)),
        "samples": Field(optional(as_int), None, "least-squares rows per iteration per episode; null: the "
                         "paper's 30 where they determine the l(l+1)/2 unknowns of H, else the unknowns plus 10",
                         bounds=(1, math.inf, False, True)),
        "max_iterations": Field(as_int, 50, "iteration limit", bounds=(1, math.inf, False, True)),
        "tol": Field(as_float, 1e-10, "stop when max|H^(j+1) - H^j| <= tol max|H^(j+1)|", bounds=POS),
        "initial_gain": Field(optional(as_matrix_or_batch), None, "K^0 (m, l - m); zeros if omitted"),
        "initial_kernel": Field(optional(as_number_or_matrix), None,
                                "H^0: a number (times identity) or an (l, l) matrix; zeros if omitted"),
        "rank_rtol": Field(optional(as_float), None, "override of the rank cut-off: singular values of the "
                           "scaled features below rank_rtol s_max count as lost rank; null (auto): below "
                           "eps max(rows, features) s_max, what the dtype can resolve", bounds=POS),
        "estimator": Field(as_str, "lstsq", "Bellman least squares: lstsq (ordinary), iv (instrumental "
                           "variables: lagged windows and the probing; consistent under measurement noise, "
                           "needs window_start or every_step)", choices=("lstsq", "iv")),
        "reuse": Field(as_reuse, "none", "value_iteration with one-step targets (beta 0): keep the rows of "
                       "every collection (all), of the last N (window N) or none, and after each collection "
                       "sweep value iteration to its fixed point on them (max_iterations counts collections); "
                       "auto: all where exact (beta 0, lstsq), else none. none (the paper's one-step VI, fresh "
                       "rows each iteration) is the default so that beta 0 stays the paper's baseline"),
        "cond_limit": Field(as_float, 1e12, "condition number above which an episode is flagged", bounds=POS),
        "divergence_limit": Field(as_float, 1e6, "an episode whose measured signals exceed this many times "
                                  "their size after the warm-up is flagged diverged and frozen",
                                  bounds=(1.0, math.inf, True, True)),
        "restart": Field(as_bool, True, "window_start: restart each iteration's behaviour trajectory from x0 "
                         "and w0 (and every exploration.segment rows from x0)"),
        "exploration": Section(doc="probing", fields={
            "schedule": Field(as_str, "window_start", "where probing enters (bursts: one physical "
                              "trajectory, guarded)", choices=("window_start", "every_step", "bursts")),
            "signal": Field(as_str, "gaussian", "probing signal", choices=("paper", "gaussian", "none")),
            "scale": Field(as_float, 0.05, "probing scale (paper signal: 0.001 is eq. 47); with "
                           "relative, a fraction of the reference size", bounds=(0.0, math.inf, False, True)),
            "relative": Field(as_bool, True, "scale times the reference size ||Cr|| ||w0|| (its amplitude), "
                              "so 1 V and 311 V learn alike; false: scale in input units (also where "
                              "the reference is zero)"),
            "input_scale": Field(optional(as_number_or_list), None, "the natural size of each input, in its "
                                 "own units (a number: every input; a list: one per input, e.g. an actuator's "
                                 "range); the probing is then scale times it, per input, instead of relative to "
                                 "the reference (an input of 1e2-1e5 times the output's size is probed too "
                                 "weakly otherwise); null: relative decides", bounds=POS),
            "segment": Field(optional(as_int), None, "window_start with restart: rows per behaviour "
                             "trajectory, restarted from x0 between (w runs on), so that unstable plants "
                             "learn from K = 0; null: l, the length of z; 0: one trajectory",
                             bounds=(0, math.inf, False, True)),
            "lead": Field(optional(as_int), None, "bursts: probed steps before each window's first "
                          "action (null: N; 2N also excites the state x[k-N])", bounds=(1, math.inf, False, True)),
        }),
        "guard": Section(doc="bursts schedule: the bound the one physical trajectory must stay in", fields={
            "max_output": Field(optional(as_float), None, "trip when |y| exceeds this (output units, V); "
                                "null: factor times the reference size ||Cr|| ||w0||", bounds=POS),
            "factor": Field(as_float, 10.0, "bound in multiples of the reference size (when max_output "
                            "is null)", bounds=POS),
        }),
        "critic": Section(doc="method critic: MLP Q-function and actor, trained with Lightning", fields={
            "hidden": Field(as_sizes, [64, 64], "critic MLP hidden layer sizes"),
            "activation": Field(as_str, "tanh", "hidden activation", choices=("tanh", "silu", "softplus")),
            "linear_actor": Field(as_bool, True, "actor u = -K zp; false: an MLP actor (K = its "
                                  "linearization at zp = 0)"),
            "actor_hidden": Field(as_sizes, [32], "MLP actor hidden layer sizes (linear_actor: false)"),
            "critic_lr": Field(as_float, 3e-3, "Adam learning rate of the critic", bounds=POS),
            "actor_lr": Field(as_float, 1e-3, "Adam learning rate of the actor", bounds=POS),
            "epochs": Field(as_int, 200, "epochs per iteration (one Trainer.fit)", bounds=(1, math.inf, False, True)),
            "actor_start": Field(as_float, 0.5, "fraction of each iteration's epochs before the actor "
                                 "trains too", bounds=(0.0, 1.0, False, True)),
            "batch_size": Field(as_int, 0, "rows per batch; 0: all rows", bounds=(0, math.inf, False, True)),
            "val_fraction": Field(as_float, 0.2, "fraction of the rows held out for validation",
                                  bounds=(0.0, 1.0, False, True)),
            "replay": Field(as_int, 1, "iterations of rows the critic fits (targets recomputed); 1: the "
                            "newest only, like value_iteration", bounds=(1, math.inf, False, True)),
            "gain_tol": Field(as_float, 1e-4, "stop when max|K^(j+1) - K^j| <= gain_tol max|K^(j+1)|", bounds=POS),
            "accelerator": Field(as_str, "cpu", "Lightning accelerator (auto: a GPU when there is one)",
                                 choices=("cpu", "auto")),
            "threads": Field(as_int, 1, "torch intra-op threads while fitting (tiny matrices); 0: leave "
                             "torch's setting", bounds=(0, math.inf, False, True)),
        }),
        "bptt": Section(doc="method bptt: gradient descent on K through the torch plant (knows the model)", fields={
            "optimizer": Field(as_str, "lbfgs", "optimizer", choices=("lbfgs", "adam")),
            "lr": Field(optional(as_float), None, "step size; null: 1.0 (lbfgs) or 0.01 (adam)", bounds=POS),
            "horizon": Field(as_int, 0, "rollout length; 0: the T with gamma^T <= 1e-12",
                             bounds=(0, math.inf, False, True)),
            "windows": Field(as_int, 64, "excited initial windows per episode", bounds=(1, math.inf, False, True)),
            "state_scale": Field(as_float, 1.0, "spread of their plant states, in reference amplitudes", bounds=POS),
            "input_scale": Field(as_float, 1.0, "spread of their inputs, in reference amplitudes", bounds=POS),
            "evaluations_per_step": Field(as_int, 20, "lbfgs: rollouts (max_iter) per optimizer step",
                                          bounds=(1, math.inf, False, True)),
            "tol": Field(as_float, 1e-9, "stop when a step changes K by at most tol max|K|", bounds=POS),
        }),
    }),
    "noise": Section(doc="noise in the learner's data only (the evaluation stays noise-free)", fields={
        "measurement": Field(as_number_or_list, 0.0, "std of the Gaussian noise on each measured y, in "
                             "units of y; a list gives one episode per value", bounds=(0.0, math.inf, False, True)),
        "process": Field(as_number_or_list, 0.0, "std of the Gaussian disturbance added to each state "
                         "x[k+1]; a list gives one episode per value", bounds=(0.0, math.inf, False, True)),
        "seed": Field(optional(as_int), None, "seed of the noise draws (default: seed + 1)"),
    }),
    "evaluation": Section(doc="noise-free rollout after learning", fields={
        "steps": Field(as_int, 2000, "rollout length in samples", bounds=(1, math.inf, False, True)),
        "tail": Field(as_float, 0.5, "fraction of the rollout, at its end, for the tracking RMS",
                      bounds=(0.0, 1.0, True, False)),
    }),
    "online": Section(doc="torch-msql online: the load step (one trajectory, bursts)", fields={
        "plant_after": Field(optional(as_mapping), None, "plant keys that change at the step, e.g. "
                             "{Ro: 40.0}; required by the online mode"),
        "steps": Field(as_int, 6000, "length of the run in samples", bounds=(1, math.inf, False, True)),
        "step_at": Field(as_int, 3000, "sample at which the plant changes", bounds=(1, math.inf, False, True)),
        "threshold": Field(as_float, 1e-6, "detection: re-learn when the relative Bellman residual of "
                           "the running policy, averaged over `window` samples, exceeds this", bounds=POS),
        "window": Field(as_int, 20, "samples averaged by the detector", bounds=(1, math.inf, False, True)),
    }),
    "logging": Section(doc="outputs", fields={
        "tensorboard": Field(as_bool, True, "write TensorBoard event files"),
        "figures": Field(as_bool, True, "draw tracking.png / .pdf (y and r against time, learned K and K*, "
                         "episode 0) into the run folder and TensorBoard"),
        "progress": Field(as_str, "auto", "progress bar", choices=("auto", "always", "never")),
    }),
})


# validation: a model of a plant without one (the plant kinds with matrices, x0 left out), the
# truth the run is compared with; next to plant in the key order.
_VALIDATION = Section(doc="the truth for a plant without a model (plant.kind gymnasium or python): H*, K*, the "
                      "errors and the closed-loop radius come from it", fields={
    "kind": Field(as_str, "none", "none: no truth (H_star, K_star null); else a model as in plant.kind",
                  choices=("none", *model_kinds())),
}, kinds={"none": {}, **{kind: {k: f for k, f in PLANT_KINDS[kind].fields.items() if k != "x0"}
                         for kind in model_kinds()}})
SCHEMA.fields = {k: v for key, section in SCHEMA.fields.items()
                 for k, v in ((key, section), *((("validation", _VALIDATION),) if key == "plant" else ()))}


def _unknown_key(key, allowed, where):
    hint = difflib.get_close_matches(str(key), list(allowed), n=1)
    did_you_mean = f"; did you mean {hint[0]!r}?" if hint else ""
    raise ConfigError(f"{where}{key}: unknown key{did_you_mean} (valid keys: {', '.join(allowed)})")


def _check_bounds(value, f: Field, where):
    if f.bounds is None or value is None:
        return
    low, high, low_open, high_open = f.bounds
    for v in value if isinstance(value, list) else [value]:
        if (v < low or (low_open and v == low)) or (v > high or (high_open and v == high)):
            lo = "(" if low_open else "["
            hi = ")" if high_open else "]"
            raise ConfigError(f"{where}: {v!r} is outside {lo}{low:g}, {high:g}{hi}")


def _resolve_section(section: Section, raw, where: str) -> dict:
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{where.rstrip('.') or 'config'}: expected a mapping of keys, got {_type_name(raw)}")
    fields = dict(section.fields)
    if section.kinds:
        kind_field = fields["kind"]
        kind = raw.get("kind", kind_field.default)
        kind = as_str(kind, f"{where}kind")
        if kind not in section.kinds:
            raise ConfigError(f"{where}kind: {kind!r} is not one of {', '.join(section.kinds)}")
        fields.update(section.kinds[kind])
    out = {}
    for key in raw:
        if key not in fields:
            _unknown_key(key, fields, where)
    for key, spec in fields.items():
        here = f"{where}{key}"
        if isinstance(spec, Section):
            out[key] = _resolve_section(spec, raw.get(key), here + ".")
            continue
        if key not in raw:
            if spec.default is REQUIRED:
                raise ConfigError(f"{here}: required key is missing ({spec.doc})")
            out[key] = copy.deepcopy(spec.default)
            continue
        value = spec.check(raw[key], here)
        if spec.choices and value not in spec.choices:
            hint = difflib.get_close_matches(str(value), spec.choices, n=1)
            extra = f"; did you mean {hint[0]!r}?" if hint else ""
            raise ConfigError(f"{here}: {value!r} is not one of {', '.join(spec.choices)}{extra}")
        _check_bounds(value, spec, here)
        out[key] = value
    return out


def resolve_config(raw: dict) -> dict:
    """Check every key of a parsed config and fill in the defaults."""
    return _resolve_section(SCHEMA, raw, "")


def load_config(path: str | Path) -> dict:
    """Read and resolve a YAML config (safe loader only)."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"config file {str(path)!r} is a folder; give a YAML file such as "
                          "configs/paper.yaml")
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})".replace("\n", " ")) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text file in UTF-8 (byte {exc.start})") from None
    except OSError as exc:
        raise ConfigError(f"config file {str(path)!r} cannot be read ({exc.strerror})") from None
    if raw is None:
        raise ConfigError(f"{path}: the file is empty (or only comments); a config needs at least a "
                          "plant section, see configs/paper.yaml")
    return resolve_config(raw)


def parse_override(text: str) -> tuple[str, Any]:
    """``"learner.beta=0"`` -> ``("learner.beta", 0)``; the value is read as YAML (numbers, lists,
    ``null``, ``true``), so ``cost.Q=[[1, 0], [0, 2]]`` works as it would in the file."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override {text!r}: expected KEY=VALUE with a dotted key, for example "
                          "learner.beta=0")
    try:
        parsed = yaml.safe_load(value) if value.strip() else None
    except yaml.YAMLError:
        raise ConfigError(f"override {text!r}: the value is not valid YAML") from None
    return key, parsed


def apply_overrides(config: dict, overrides: dict[str, Any] | list[str] | None) -> dict:
    """A resolved copy of ``config`` with dotted keys set: ``{"learner.beta": 0}`` or
    ``["learner.beta=0"]``. ``config`` may be raw or resolved; it is not modified. Every key is
    checked by the schema afterwards (an unknown key gets its "did you mean")."""
    out = copy.deepcopy(config)
    items = [parse_override(o) for o in overrides] if isinstance(overrides, list) else \
        list((overrides or {}).items())
    for key, value in items:
        node, parts = out, key.split(".")
        for depth, part in enumerate(parts[:-1]):
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            elif not isinstance(child, dict):
                raise ConfigError(f"override {key}: {'.'.join(parts[:depth + 1])} is "
                                  f"{_type_name(child)}, not a section")
            node = child
        node[parts[-1]] = copy.deepcopy(value)
    return resolve_config(out)


def describe_schema(section: Section = SCHEMA, prefix: str = "") -> list[tuple[str, str, str]]:
    """(key, default, doc) rows for the README's config reference."""
    rows = []
    items = list(section.fields.items())
    for kind, fields in section.kinds.items():
        items += [(f"{k} ({kind})", v) for k, v in fields.items()]
    for key, spec in items:
        if isinstance(spec, Section):
            rows += describe_schema(spec, f"{prefix}{key}.")
        else:
            default = "required" if spec.default is REQUIRED else repr(spec.default)
            doc = spec.doc + (f" ({' | '.join(spec.choices)})" if spec.choices else "")
            rows.append((f"{prefix}{key}", default, doc))
    return rows


def reference_markdown() -> str:
    """The README's config reference table, generated from the schema."""
    lines = ["| key | default | meaning |", "| --- | --- | --- |"]
    for key, default, doc in describe_schema():
        lines.append(f"| `{key}` | `{default}` | {doc.replace('|', '/')} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``torch-msql config-reference``: print the README's config reference table."""
    print(reference_markdown())
    return 0


if __name__ == "__main__":  # python -m torch_msql.run.config  prints the reference table
    raise SystemExit(main())
