"""``learn(problem, method, **settings) -> Result``: the library's one call, the command line's run.

    >>> import torch_msql as tm
    >>> problem = tm.TrackingProblem(tm.LinearPlant.ups_inverter(), tm.Exosystem.sinusoid(50.0, 1.0, 0.0, 1e-4),
    ...                              Q=0.1, R=1e-3, gamma=0.009)
    >>> result = tm.learn(problem, beta=4)
    >>> result.status, result.K_rel_error           # doctest: +SKIP

The settings are the keys of a config's ``learner`` section and of ``learner.exploration``, by
their names (``beta=0``, ``samples=200``, ``scale=0.1``, ``schedule="bursts"``), or a whole nested
section (``guard={...}``, ``critic={...}``, ``bptt={...}``). They are checked by the config's own
schema, so a wrong name, type or value is the same one-line :class:`~torch_msql.errors.ConfigError`
the command line prints, and every default is the config's. The learner is built by the same
registry as ``train`` (:data:`.build.LEARNERS`): the same excitation, stabilizing-gain, samples,
memory, servo and plant-without-a-model checks, the same threads default; the result is built by the same function as
result.json (:func:`.result.result_fields`), so ``learn(problem).fields`` and a ``train`` run's
result.json of the same problem and settings agree key by key (timings aside).
"""

from __future__ import annotations

import time

import torch

from ..errors import ConfigError
from ..learning.features import check_samples, default_samples
from ..system.problem import TrackingProblem
from ..system.protocol import is_black_box
from .build import build_ground_truth, build_learner, check_black_box_learning, check_servo_method
from .config import SCHEMA, Section, _resolve_section, _unknown_key
from .fields import as_int
from .limits import check_data_size
from .result import IterationCost, Result, controller_sizes, history_record, result_fields

__all__ = ["learn"]

_LEARNER = SCHEMA.fields["learner"]
_EXPLORATION = _LEARNER.fields["exploration"]
_SECTIONS = tuple(k for k, f in _LEARNER.fields.items() if isinstance(f, Section))


def _learner_section(method: str, window: int, settings: dict) -> dict:
    """The ``learner`` config section of ``settings`` (by key name), checked and with its defaults."""
    raw: dict = {"method": method, "window": window, "exploration": {}}
    for key, value in settings.items():
        if key in _SECTIONS:          # a whole section; one that is not a mapping the schema refuses
            raw[key] = {**raw.get(key, {}), **value} if isinstance(value, dict) else value
        elif key in ("method", "window"):
            raise ConfigError(f"learn: {key} is given by the {'method argument' if key == 'method' else 'problem'}; "
                              f"drop {key}=")
        elif key in _LEARNER.fields:
            raw[key] = value
        elif key in _EXPLORATION.fields:
            raw["exploration"][key] = value
        else:                         # the schema's own unknown-key message, over both sections
            _unknown_key(key, [k for k in (*_LEARNER.fields, *_EXPLORATION.fields) if k not in ("method", "window")],
                         "learn: ")
    return _resolve_section(_LEARNER, raw, "learner.")


def learn(problem: TrackingProblem, method: str = "value_iteration", *, seed: int = 0, probing=None,
          evaluate: bool = True, name: str = "learn", **settings) -> Result:
    """Learn the tracking controller of ``problem`` from its plant's data; returns a :class:`Result`.

    Parameters
    ----------
    problem : TrackingProblem
        The plant (with a model, or a black box behind :class:`~torch_msql.system.protocol.BlackBoxPlant`),
        the reference, the weights Q, R, the discount gamma and the window N, batched over episodes.
    method : str
        ``learner.method``: value_iteration (the paper's multistep Q-learning; ``beta=0``: one-step),
        policy_iteration (needs a stabilizing ``initial_gain``), hybrid, identify, critic or bptt.
    seed : int
        Seeds torch and the probing (the config's ``seed``).
    probing : Probing, optional
        A probing of your own instead of the settings' (``signal``, ``scale``, ...).
    evaluate : bool
        Run the noise-free evaluation rollouts (result.json's ``evaluation``; a gain that blows
        them up is never ``ok``).
    name : str
        The result's ``name``.
    **settings
        Keys of the config's ``learner`` and ``learner.exploration`` sections (``beta``,
        ``samples``, ``max_iterations``, ``tol``, ``initial_gain``, ``signal``, ``scale``,
        ``schedule``, ...), or a nested ``guard``, ``critic`` or ``bptt`` section.

    Returns
    -------
    Result
        ``.K (batch, m, nzp)``, ``.H (batch, l, l)``, ``.status``, ``.truth`` (H*, K* of the model,
        None without one), ``.K_rel_error`` (relative), ``.excess_cost``, ``.history``,
        ``.controller()``, ``.to_json()``.

    Raises
    ------
    ConfigError
        One line naming the setting that is wrong: an unknown name, a type, a value out of range,
        too few samples for the unknowns of H, a probing that cannot excite them.
    """
    if not isinstance(problem, TrackingProblem):
        raise ConfigError(f"learn: problem must be a TrackingProblem, got {type(problem).__name__}")
    seed = as_int(seed, "seed")                   # the config's own check of its seed
    learner_cfg = _learner_section(method, problem.window, settings)
    if learner_cfg["samples"] is None:            # the config's null: enough rows for H's unknowns
        learner_cfg["samples"] = default_samples(problem.nz)
    check_samples(learner_cfg["samples"], problem.nz)
    if problem.servo is not None:
        check_servo_method(method)
    if is_black_box(problem.plant):
        noise = getattr(problem, "noise", None)
        process = noise.process.tolist() if noise is not None else 0.0
        check_black_box_learning(problem.plant, "plant without a model", method,
                                 learner_cfg["exploration"]["schedule"], process)
    config = {"name": name, "seed": seed, "learner": learner_cfg,
              "evaluation": _resolve_section(SCHEMA.fields["evaluation"], {}, "evaluation."),
              "cost": {"formulation": "servo" if problem.servo is not None else "lqt"},
              "validation": {"kind": "none"}}
    check_data_size(config, problem)
    torch.manual_seed(seed)
    learner = build_learner(config, problem, probing)
    truth = build_ground_truth(problem)
    cost = IterationCost(problem, truth)
    history = []
    start = time.perf_counter()
    while not learner.done:
        info = learner.step()
        history.append(history_record(info, learner, truth, cost))
    source = None if truth is None else "validation" if is_black_box(problem.plant) else "plant"   # H*, K*: from
    fields = result_fields(config, problem, truth, learner, history, "completed", time.perf_counter() - start,
                           evaluate, cost, source=source)
    return Result(fields, controller_sizes(problem))
