"""Command line: learn a tracking controller from a recorded log, no simulator involved.

    torch-msql fit --config CFG --data FILE [--run-dir DIR] [--set KEY=VALUE ...]
    python -m torch_msql.fit ...          the same

FILE: CSV, NPZ or Parquet (:mod:`.datafile`). The config needs only ``cost`` and ``learner``
(window N, gamma, the method, its settings). The validation truth (H*, K*, the errors and the
noise-free evaluation of result.json), as in ``train``: ``plant`` when it has a model, else the
``validation:`` model (for a log of a plant without one, or no ``plant`` at all), with
``reference`` or else the logged one. Without a model ``H_star``, ``K_star`` and the errors are
null and the summary says so. The reference generator the learners use (F for its invariants;
identify also Cr) is fitted from the logged w and r.

Methods that are correct off policy on one-step rows of logged data (:mod:`..learning.recorded`):
``value_iteration`` with ``beta: 0`` (the default here: one-step value iteration with greedy
targets, iterated on the same rows), ``policy_iteration`` from ``learner.initial_gain`` and
``identify``. Multistep targets (``beta > 0``) need on-policy data and are refused.

Before learning, each with one message, exit 2 and nothing written: the file's format, columns
and numbers; enough samples for the l(l+1)/2 unknowns; the reference generator fits the logged
w and r; the log excites every direction K needs (the missing ones are named); the validation
model, if any, predicts the logged y from the logged u within what measurement noise explains
(:mod:`..system.validation`: a wrong sampling period or another plant is refused). Then a fresh run
folder (:mod:`.rundir`, never an existing one) gets ``config.yaml``, ``result.json`` (the keys of
``torch-msql train``'s where they apply, plus ``data``) and TensorBoard scalars.
"""

from __future__ import annotations

import hashlib
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
import yaml

from ..baselines.identify import IdentifyLearner
from ..errors import ConfigError
from ..formatting import json_floats as _floats, yaml_text
from ..learning.base import max_abs_error as _max_abs
from ..learning.features import num_features
from ..learning.policy_iteration import PolicyIterationLearner
from ..learning.recorded import (_windows, fit_exosystem, missing_excitation, recorded_problem,
                                 recorded_transitions)
from ..learning.value_iteration import MultistepQLearner
from ..system.servo import InternalModel, carry_servo, no_reference
from ..system.problem import TrackingProblem
from ..system.validation import mismatch_text, prediction_residual
from .plant_kinds import build_plant, model_kinds
from .build import DTYPES, build_problem, initial_guess, learner_settings, resolve_device
from .config import apply_overrides, parse_override
from .datafile import DataError, Recording, load_recording
from .exits import command_parser, run_main
from ..threads import set_threads
from .result import result_fields
from .scalars import ScalarLogger
from .rundir import atomic_write_json, atomic_write_text, claim_run_dir, new_run_dir
from .summary import format_summary
from .tracking_plot import write_tracking_figure

__all__ = ["main", "fit_recording", "resolve_fit_config", "FIT_METHODS", "EXOSYSTEM_RTOL"]

FIT_METHODS = {"value_iteration": MultistepQLearner, "policy_iteration": PolicyIterationLearner,
               "identify": IdentifyLearner}
# The logged w and r must follow w[k+1] = F w[k], r = Cr w to this relative residual: a
# simulated or generated reference leaves rounding (1e-15), a file of six significant digits
# about 1e-6; a reference that no linear F generates (noise, a hand-edited log) leaves order one.
EXOSYSTEM_RTOL = 1e-5
# plant kinds that carry a model (the validation truth); others (a simulator of the user's) none


def _given(raw: dict, *keys) -> bool:
    """``raw[k1][k2]...`` is there and not null."""
    node = raw
    for key in keys:
        if not isinstance(node, dict) or node.get(key) is None:
            return False
        node = node[key]
    return True


def resolve_fit_config(raw: dict, overrides: list[str] | None = None) -> tuple[dict, dict]:
    """The resolved config and which of its parts the user gave: ``{"plant": bool, "reference":
    bool}``; the parts not given are null. ``learner.beta`` defaults to 0 here; a multistep one is
    refused (module doc)."""
    if not isinstance(raw, dict):
        raise ConfigError("config: expected a mapping of keys")
    overrides = list(overrides or [])
    set_keys = {parse_override(o)[0] for o in overrides}
    given = {s: _given(raw, s) or any(k.split(".")[0] == s for k in set_keys) for s in ("plant", "reference")}
    explicit_beta = _given(raw, "learner", "beta") or "learner.beta" in set_keys
    # The schema has no "no plant" (plant.kind defaults to state_space, whose A, B, C are required,
    # and train needs that), so a section left out resolves as a placeholder, null afterwards.
    stand_in = {s: {"kind": "ups_inverter"} if s == "plant" else {} for s in given if not given[s]}
    config = apply_overrides({**raw, **stand_in},
                             overrides if explicit_beta else ["learner.beta=0", *overrides])
    for section in stand_in:
        config[section] = None
    if given["plant"] and config["plant"]["kind"] in model_kinds() and config["validation"]["kind"] != "none":
        raise ConfigError(f"validation: only for a log of a plant without a model (no plant, or plant.kind "
                          f"gymnasium or python); a {config['plant']['kind']} plant is its own truth: remove "
                          "validation")
    method = config["learner"]["method"]
    if method not in FIT_METHODS:
        raise ConfigError(f"learner.method: {method} cannot learn from a recorded log; fit offers "
                          f"{', '.join(FIT_METHODS)} (correct off policy on one-step rows)")
    if method == "value_iteration" and config["learner"]["beta"] > 0:
        raise ConfigError(f"learner.beta: {config['learner']['beta']:g} asks for multistep targets, which "
                          "sum the costs of the next N_j logged actions as if the evaluated policy had "
                          "taken them; a log holds the recorder's actions (off-policy data), so the targets "
                          "would be biased. Set learner.beta: 0 (one-step value iteration, the default here)")
    if config["learner"]["estimator"] == "iv":
        raise ConfigError("learner.estimator: iv reads the probing off the data with the behaviour's gain, "
                          "which a log does not hold (the recorder's controller is unknown); use "
                          "learner.estimator: lstsq")
    return config, given


def _batch(rec: Recording, config: dict, like) -> tuple[int, torch.Tensor]:
    gamma = torch.as_tensor(config["cost"]["gamma"], **like).reshape(-1)
    E, G = len(rec.episodes), gamma.shape[0]
    if E != G and 1 not in (E, G):
        raise ConfigError(f"cost.gamma: gives {G} values but the log holds {E} episodes; give one "
                          "gamma per episode or a single one")
    batch = max(E, G)
    return batch, gamma.expand(batch).clone()


def _weight(value, size: int, key: str, signal: str, like) -> torch.Tensor:
    W = torch.as_tensor(np.array(value, dtype=float), **like)
    if W.dim() != 0 and tuple(W.shape) != (size, size):
        raise ConfigError(f"{key}: expected a scalar or a ({size}, {size}) matrix (the log has {size} "
                          f"{signal}), got {tuple(W.shape)}")
    return W


def _signals(rec: Recording, batch: int, like) -> dict[str, torch.Tensor]:
    out = {}
    for s in ("u", "y", "r", "w"):
        t = torch.as_tensor(rec.signal(s), **like)
        out[s] = t.expand(batch, *t.shape[1:]).clone() if t.shape[0] != batch else t
    return out


def _check_exosystem(res_w: torch.Tensor, res_r: torch.Tensor, rec: Recording, where: str) -> None:
    for name, res, law in (("w", res_w, "w[k+1] = F w[k] (an autonomous reference generator)"),
                           ("r", res_r, "r[k] = Cr w[k]")):
        bad = torch.nonzero(~(res <= EXOSYSTEM_RTOL)).flatten().tolist()
        if bad:
            b = bad[0]
            raise DataError(f"{where}: the logged {name} does not follow {law}: relative residual "
                            f"{float(res[b]):.3g} > {EXOSYSTEM_RTOL:g} in episode "
                            f"{rec.episodes[b % len(rec.episodes)]}; "
                            "log the reference generator's state w and r = Cr w as the controller saw them")


def truth_model(config: dict, given: dict) -> tuple[dict | None, str | None]:
    """The model section the run is validated against and where it is from: ``plant`` when it
    has a model, else ``validation`` unless its kind is none; ``(None, None)`` without a model."""
    if given["plant"] and config["plant"]["kind"] in model_kinds():
        return config["plant"], "plant"
    if config["validation"]["kind"] != "none":
        return config["validation"], "validation"
    return None, None


def _validation(config: dict, given: dict, exo, batch: int, rows: int, sizes: tuple, device):
    """The validation problem (a :class:`TrackingProblem` of :func:`truth_model`) and its truth,
    or (None, None) when the config gives no model. Without ``reference`` the one fitted from the
    log stands in for it."""
    model, source = truth_model(config, given)
    if model is None:
        return None, None
    plant, _ = build_plant(model, dict(dtype=DTYPES[config["dtype"]], device=device), prefix=f"{source}.")
    if (plant.ninputs, plant.noutputs) != sizes[:2]:     # before the reference is checked against it
        raise ConfigError(f"{source}: the validation model has m = {plant.ninputs}, p = {plant.noutputs} "
                          f"but the log has m = {sizes[0]}, p = {sizes[1]} (columns u, y)")
    # the model as the plant of a train config (a black-box plant is never built here)
    cfg = apply_overrides(config, {"learner.samples": max(rows, 1), "plant": model, "validation": None})
    if not given["reference"]:
        cfg = apply_overrides(cfg, {"reference": {"kind": "exosystem", "F": exo.F.tolist(),
                                                  "w0": exo.w0.tolist(), "Cr": exo.Cr.tolist()}})
    problem = build_problem(cfg, device)
    reference = problem.servo.exo if problem.servo is not None else problem.exo     # the user's
    m, p, q = problem.plant.ninputs, problem.plant.noutputs, reference.nstates
    if (m, p, q) != sizes:
        raise ConfigError(f"{source}: the validation model has m = {m}, p = {p}, q = {q} but the log has "
                          f"m = {sizes[0]}, p = {sizes[1]}, q = {sizes[2]} (columns u, y, w)")
    for key in ("F", "Cr"):      # K* of another reference generator would validate nothing
        given_M, logged = getattr(reference, key), getattr(exo, key).to(reference.F.dtype)
        gap = (given_M - logged).abs().flatten(1).amax(-1) / logged.abs().flatten(1).amax(-1).clamp_min(1e-300)
        if bool((gap > EXOSYSTEM_RTOL).any()):
            raise ConfigError(f"reference: its {key} differs from the one the logged w and r follow "
                              f"(relative {float(gap.max()):.3g}); give the reference the log was recorded "
                              "with, or leave reference out to validate with the logged one")
    if problem.batch != batch:
        if problem.batch != 1:
            raise ConfigError(f"{source}: the validation model gives {problem.batch} episodes but the log "
                              f"{batch}; one model per episode or a single one")
        part = TrackingProblem(problem.plant, problem.exo, problem.Q, problem.R, problem.gamma,
                               problem.window, problem.x0, batch=batch, check=False)
        problem = carry_servo(problem, part, torch.zeros(batch, dtype=torch.long))
    return problem, problem.ground_truth()


def _check_model_fits(vproblem: TrackingProblem, u: torch.Tensor, y: torch.Tensor, N: int, where: str,
                      source: str) -> None:
    """The validation model's one-step prediction residual on the logged u, y
    (:mod:`..system.validation`): a model the log refutes validates nothing, so it is refused."""
    windows = _windows(u, y, u[..., :0], N)[:, :-1]            # [ubar; ybar] before k = N .. T-1
    res = prediction_residual(vproblem, windows, y[:, N:])
    text = mismatch_text(res, "the log")
    if text is not None:
        raise DataError(f"{where}: {text.replace('the validation model', f'the {source} model', 1)}; a wrong "
                        f"sampling period ({source}.T) or another plant: give the model the log was "
                        f"recorded from, or leave {source} out")


class _FitLogger(ScalarLogger):
    """``train``'s TensorBoard scalars; without a model no ``error/`` tags (nothing to measure
    against) rather than NaN ones."""

    def __init__(self, run_dir: Path, enabled: bool, config: dict, learner, truth):
        super().__init__(run_dir, enabled, config, learner, truth)
        self.has_truth = truth is not None

    def iteration(self, j: int, record: dict):
        if self.has_truth or self.writer is None:
            return super().iteration(j, record)
        dH = torch.tensor([v for v in record["dH"] if v is not None] or [float("nan")])
        self.writer.add_scalar("convergence/dH_max", dH.max().item(), j)
        self.writer.add_scalar("convergence/dH_median", dH.median().item(), j)
        self.writer.add_scalar(self.schedule_tag, record["N_j"], j)
        self.writer.add_scalar("data/rank_min", min(record["rank"]), j)
        conds = [c for c in record["cond"] if c is not None and c > 0]   # 0: a solve of NaN rows
        self.writer.add_scalar("data/log10_cond_max", math.log10(max(conds)) if conds else math.inf, j)


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _nulls(batch: int) -> list:
    return [None] * batch


def _record(info, learner, truth) -> dict:
    batch = learner.H.shape[0]
    return {"iteration": info.iteration, "N_j": info.N_j, "dH": _floats(info.dH),
            "H_error": _floats(_max_abs(learner.H, truth.H)) if truth is not None else _nulls(batch),
            "K_error": _floats(_max_abs(learner.K, truth.K)) if truth is not None else _nulls(batch),
            "rank": info.rank.cpu().tolist(), "cond": _floats(info.cond)}


def servo_signals(sig: dict, a: torch.Tensor) -> dict:
    """A log's signals ``(batch, T, .)`` as the servo error system sees them, ``(batch, T - d, .)``:
    ``v[k] = u[k] + a_{d-1} u[k-1] + ... + a_0 u[k-d]`` and ``e[k] = y[k] - r[k]`` for k >= d, no
    reference (r zero, w empty)."""
    u, d = sig["u"], a.shape[-1]
    T = u.shape[1]
    v = u[:, d:].clone()
    for i in range(d):
        v = v + a[:, i].reshape(-1, 1, 1).to(u.dtype) * u[:, i:T - d + i]
    e = (sig["y"] - sig["r"])[:, d:]
    return {"u": v, "y": e, "r": torch.zeros_like(e), "w": e.new_zeros(*e.shape[:2], 0)}


def _fit_window(config: dict, given: dict, exo, servo: bool, like) -> int:
    """``learner.window: null`` in fit: 2 under lqt; under servo the validation model's error-system
    observability index (at least 2) for the logged reference ``exo``, which a log alone does not tell."""
    if not servo:
        return 2
    model, _ = truth_model(config, given)
    if model is None:
        raise ConfigError("learner.window: under cost.formulation servo give the window (at least the "
                          "observability index of the error system, n + p d for d the degree of the "
                          "reference's minimal polynomial), or a validation model to read it from")
    cfg = apply_overrides(config, {"plant": model, "validation": None, "learner.window": None,
                                   "learner.samples": 10 ** 9,
                                   "reference": {"kind": "exosystem", "F": exo.F[:1].tolist(),
                                                 "w0": exo.w0[:1].tolist(), "Cr": exo.Cr[:1].tolist()}})
    return build_problem(cfg, like["device"]).window


def _result(config, data_info: dict, learner, vproblem, truth, source, history, learn_time) -> dict:
    """result.json: the fields of ``torch-msql train``'s result (:func:`.result.result_fields`, judged
    on the validation model; null where they need a model and the config gives none), plus
    ``data`` and ``validation``."""
    fields = result_fields(config, vproblem, truth, learner, history, "completed", learn_time,
                           evaluate=truth is not None, schedule="recorded", source=source)
    fields["data"] = data_info
    fields["validation"] = None if truth is None else {"plant": "config" if source == "plant" else source,
                                                       "reference": data_info["reference"]}
    return fields


def _summary(result: dict, run_dir) -> str:
    """:func:`format_summary`, with n/a where there is no model to compare with."""
    if result["K_star"] is not None:
        return format_summary(result, run_dir)
    n = result["episodes"]
    shown = {**result, "H_error": _nulls(n), "K_error": _nulls(n), "H_error_determined": None,
             "evaluation": {"tracking_rms": _nulls(n), "tracking_rms_star": _nulls(n)}}
    return format_summary(shown, run_dir)       # which notes that there is no model, once


def fit_recording(config: dict, given: dict, data: str | Path, run_dir: str | Path | None = None, *,
                  root: str | Path = "runs", echo: bool = True) -> dict:
    """Learn from the log ``data`` with the resolved ``config`` (``given``: see
    :func:`resolve_fit_config`); returns the result written to ``run_dir``/result.json."""
    start = time.perf_counter()
    servo = config["cost"].get("formulation", "lqt") == "servo"
    torch.manual_seed(config["seed"])
    set_threads(config.get("threads", 0))
    like = dict(dtype=DTYPES[config["dtype"]], device=resolve_device(config["device"]))
    rec = load_recording(data)
    where = f"--data {str(data)!r}"
    batch, gamma = _batch(rec, config, like)
    sig = _signals(rec, batch, like)
    m, p, q = sig["u"].shape[-1], sig["y"].shape[-1], sig["w"].shape[-1]
    exo, res_w, res_r = fit_exosystem(sig["w"], sig["r"])
    _check_exosystem(res_w, res_r, rec, where)
    internal = InternalModel.of(exo.F, exo.Cr) if servo else None
    if servo:                   # the log as the error system sees it: v = phi(q) u and e = y - r
        sig = servo_signals(sig, internal.a)
    if config["learner"]["window"] is None:     # null: 2, as for a plant without a model
        config["learner"]["window"] = _fit_window(config, given, exo, servo, like)
    N = config["learner"]["window"]
    samples, q_learn = sig["u"].shape[1], sig["w"].shape[-1]
    l = (m + p) * N + q_learn + m
    rows, f = samples - N, num_features(l)
    if rows < f:
        raise DataError(f"{where}: {rec.samples} samples per episode give {max(rows, 0)} rows (T - N"
                        f"{' - d' if servo else ''}, N = {N}), fewer than the {f} unknowns of H (l(l+1)/2, "
                        f"l = {l}); record at least {f + rec.samples - rows} samples per episode")
    Q = _weight(config["cost"]["Q"], p, "cost.Q", "outputs", like)
    R = _weight(config["cost"]["R"], m, "cost.R", "inputs", like)
    problem = recorded_problem(no_reference(batch, p, like) if servo else exo, m, Q, R, gamma, N)
    transitions, scale = recorded_transitions(problem, sig["u"], sig["y"], sig["r"], sig["w"])
    missing = missing_excitation(problem, transitions)
    if missing:
        b, what = missing[0]
        others = f" (and {len(missing) - 1} more episode(s))" if len(missing) > 1 else ""
        raise DataError(f"{where}: episode {rec.episodes[b % len(rec.episodes)]} does not excite what K "
                        f"needs{others}: {what}; record with an exciting input (for example white "
                        "noise added to u)")
    vproblem, truth = _validation(config, given, exo, batch, rows, (m, p, q), like["device"])
    if vproblem is not None:
        _check_model_fits(vproblem, sig["u"], sig["y"], N, where, truth_model(config, given)[1])
    H0, K0 = initial_guess(config, problem)
    learner = FIT_METHODS[config["learner"]["method"]](problem, learner_settings(config), None,
                                                      H0=H0, K0=K0, signal_scale=scale)
    learner.transitions[:] = rec.samples
    data_info = {"path": str(Path(data).resolve()), "format": rec.format, "sha256": _sha256(str(data)),
                 "episodes": rec.episodes, "samples": rec.samples, "rows": rows,
                 "sizes": {"m": m, "p": p, "q": q},
                 "reference": "config" if given["reference"] else "log",
                 "exosystem_fit": {"F": _floats(exo.F), "Cr": _floats(exo.Cr),
                                   "residual_w": _floats(res_w), "residual_r": _floats(res_r)}}

    # every check passed: from here on a fresh folder is written
    run_dir = claim_run_dir(run_dir) if run_dir is not None else new_run_dir(config["name"], root)
    written = {**config, "learner": {k: v for k, v in config["learner"].items() if k != "samples"}}  # rows: the log's
    atomic_write_text(run_dir / "config.yaml", yaml_text(written))
    logger = _FitLogger(run_dir, config["logging"]["tensorboard"], written, learner, truth)
    history = []
    learning = time.perf_counter()
    if isinstance(learner, MultistepQLearner):
        learner.fix_rows(transitions)       # the same rows every iteration: factored once
    while not learner.done:
        info = learner.learn(transitions, 1)
        history.append(_record(info, learner, truth))
        logger.iteration(info.iteration, history[-1])
    learn_time = time.perf_counter() - learning
    result = _result(config, data_info, learner, vproblem, truth, truth_model(config, given)[1], history,
                     learn_time)
    result["internal_model"] = None if internal is None else {
        "a": _floats(internal.a), "Cr": _floats(exo.Cr.expand(batch, -1, -1))}
    result["wall_time_s"] = time.perf_counter() - start
    atomic_write_json(run_dir / "result.json", result)
    logger.close(result)
    if config["logging"].get("figures", True):
        model = truth_model(config, given)[0]
        write_tracking_figure(run_dir, config, vproblem, learner.K, truth.K if truth is not None else None,
                              config["logging"]["tensorboard"], model["kind"] if model else None)
    if echo:
        print(_summary(result, run_dir))
    return result


def _read_raw(path: str) -> dict:
    """The config as written (to tell which sections the user gave; resolved afterwards)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} " + ("is a folder" if path.is_dir() else "does not exist"))
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})".replace("\n", " ")) from None
    except (UnicodeDecodeError, OSError) as exc:
        raise ConfigError(f"config file {str(path)!r} cannot be read ({exc})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping of keys (cost, learner, ...), got "
                          f"{type(raw).__name__}")
    return raw


def _parser():
    p = command_parser("torch-msql fit", __doc__.split("\n\n")[0])
    p.add_argument("--data", metavar="FILE", required=True, help="recorded log: .csv, .npz or .parquet "
                   "(columns u1..um, y1..yp, r1..rp, w1..wq, optional episode)")
    return p


def _fit(args) -> int:
    if args.config is None:
        raise ConfigError("--config FILE is required (it needs only cost and learner)")
    config, given = resolve_fit_config(_read_raw(args.config), args.overrides)
    fit_recording(config, given, args.data, args.out)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``torch-msql fit`` / ``python -m torch_msql.fit``; the exit status (:mod:`.exits`)."""
    return run_main(_fit, _parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

