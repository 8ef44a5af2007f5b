"""From a resolved config to torch objects, with the checks that need the plant itself.

Every failure is a :class:`MsqlInputError` whose message starts with the config key to change.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from ..baselines.bptt import BPTTLearner, BPTTSettings
from ..baselines.identify import IdentifyLearner
from ..errors import ConfigError
from .arrays import batched, check_shape, common_batch, list_sizes
from .plant_kinds import build_plant
from ..learning.base import IterativeLearner
from ..learning.excitation import check_excitation
from ..learning.features import check_samples, default_samples
from ..learning.guard import GuardSettings
from ..learning.hybrid import HybridLearner
from ..learning.policy_iteration import PolicyIterationLearner, check_stabilizing
from ..learning.probing import Probing, relative_scale
from ..learning.value_iteration import LearnerSettings, MultistepQLearner
from ..system.exosystem import Exosystem
from ..system.noise import Noise
from ..system.problem import TrackingProblem, weight_matrix
from ..system.protocol import BlackBoxPlant, is_black_box, model_problem
from ..system.reconstruction import default_window
from ..system.riccati import GroundTruth
from ..system.servo import black_box_servo_problem, check_servo, error_system, minimal_polynomial, servo_problem

__all__ = ["resolve_device", "build_problem", "build_learner", "build_ground_truth", "DTYPES", "LEARNERS",
           "register", "kernel_learner", "kernel_builder", "settings_from", "learner_settings", "guard_settings",
           "critic_settings", "bptt_settings"]

DTYPES = {"float64": torch.float64, "float32": torch.float32}


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device: 'cuda' was asked for but no CUDA device is available; use cpu or auto")
    return torch.device(name)


def _build_reference(cfg: dict, T_plant, like) -> Exosystem:
    if cfg["kind"] == "sinusoid":
        T = cfg["T"] if cfg["T"] is not None else T_plant
        if T is None:
            raise ConfigError("reference.T: a sinusoid needs the sampling period; set reference.T "
                              "(a state_space plant does not carry one)")
        common_batch(list_sizes(cfg, ("freq_hz", "amplitude", "phase"), "reference."))
        T = torch.as_tensor(T, **like).reshape(-1)
        return Exosystem.sinusoid(cfg["freq_hz"], cfg["amplitude"], cfg["phase"], T, **like)
    F = batched(cfg["F"], 2, "reference.F", like)
    w0 = batched(cfg["w0"], 1, "reference.w0", like)
    Cr = batched(cfg["Cr"], 2, "reference.Cr", like)
    q = F.shape[-1]
    check_shape(F, (q, q), "reference.F", "square, q x q")
    check_shape(w0, (q,), "reference.w0", f"q = {q} from F")
    check_shape(Cr, (Cr.shape[-2], q), "reference.Cr", f"q = {q} columns from F")
    common_batch({"reference.F": F.shape[0], "reference.w0": w0.shape[0], "reference.Cr": Cr.shape[0]})
    return Exosystem(F, w0, Cr)


def _weight(value, size: int, key: str, like) -> torch.Tensor:
    """A cost weight: a scalar (the problem makes it that times the identity) or ``(size, size)``."""
    W = torch.as_tensor(np.array(value, dtype=float), **like)
    if W.dim() != 0 and tuple(W.shape) != (size, size):
        raise ConfigError(f"{key}: expected a scalar or a ({size}, {size}) matrix, got {tuple(W.shape)}")
    return W


def build_noise(config: dict, batch: int, like) -> Noise | None:
    """The learner's measurement noise and process disturbance (None when both are zero)."""
    nc = config["noise"]
    seed = nc["seed"] if nc["seed"] is not None else config["seed"] + 1
    noise = Noise(nc["measurement"], nc["process"], batch, seed=seed, **like)
    return noise if noise.enabled else None


def _check_black_box(config: dict, plant: BlackBoxPlant) -> None:
    """What a plant seen only through reset/step cannot do, refused before anything runs."""
    lc = config["learner"]
    check_black_box_learning(plant, f"{config['plant']['kind']} plant", lc["method"], lc["exploration"]["schedule"],
                             config["noise"]["process"])


def check_black_box_learning(plant: BlackBoxPlant, what: str, method: str, schedule: str, process_noise) -> None:
    """``method`` under ``schedule`` on a plant seen only through reset/step (``what``: how the
    messages name it), with ``process_noise`` (a level or a list): one :class:`ConfigError` line
    for what it cannot do (the command line's and :func:`~.learn.learn`'s)."""
    if method in ("critic", "bptt"):
        raise ConfigError(f"learner.method: {method} needs a plant it can simulate in parallel rows "
                          f"(critic) or differentiate (bptt); a {what} runs one trajectory per episode: "
                          "use value_iteration, policy_iteration, hybrid or identify")
    if schedule == "window_start" and not plant.branchable:
        raise ConfigError(f"learner.exploration.schedule: window_start branches every row off the behaviour "
                          f"trajectory, which needs the plant's save() and restore(); this {what} has "
                          "none: use bursts (one trajectory, guarded) or every_step with learner.beta: 0")
    if any(v != 0 for v in np.atleast_1d(process_noise)):
        raise ConfigError(f"noise.process: the learner cannot disturb the state of a {what} (it sees "
                          "only y); put the disturbance into the plant itself and set noise.process: 0")


def _validation_problem(config: dict, plant, exo, Q, R, gamma, batch: int, like,
                        servo: bool = False) -> TrackingProblem | None:
    """The model problem of ``validation:`` (None: kind none), with the plant's sizes and episodes."""
    vc = config["validation"]
    if vc["kind"] == "none":
        return None
    if not is_black_box(plant):
        raise ConfigError(f"validation: only for a plant without a model (plant.kind gymnasium or python); "
                          f"a {config['plant']['kind']} plant is its own truth: remove validation")
    model, _ = build_plant(vc, like, prefix="validation.")
    if (model.ninputs, model.noutputs) != (plant.ninputs, plant.noutputs):
        raise ConfigError(f"validation: the model has m = {model.ninputs} inputs and p = {model.noutputs} "
                          f"outputs but the plant has m = {plant.ninputs}, p = {plant.noutputs}")
    if model.batch not in (1, batch):
        raise ConfigError(f"validation: gives {model.batch} episodes but the plant gives {batch}; one model "
                          "per episode or a single one")
    if servo:       # the model's error system, from rest like the plant after its reset
        return servo_problem(model, exo, Q, R, gamma, config["learner"]["window"], batch=batch)
    return TrackingProblem(model, exo, Q, R, gamma, config["learner"]["window"], batch=batch)


def build_problem(config: dict, device: torch.device | None = None) -> TrackingProblem:
    """The tracking problem of a resolved config, checked against the method's assumptions.

    A plant without a model (``plant.kind`` gymnasium or python) gets the checks that need a
    model on its ``validation`` model, if any (``problem.validation``; see :func:`model_problem`)."""
    device = device or resolve_device(config["device"])
    like = dict(dtype=DTYPES[config["dtype"]], device=device)
    plant, T = build_plant(config["plant"], like, config["seed"])
    if is_black_box(plant):
        _check_black_box(config, plant)
        T_model = config["validation"].get("T")     # a sinusoid's default sampling period
        T = torch.as_tensor(T_model, **like).reshape(-1) if T_model is not None else None
    exo = _build_reference(config["reference"], T, like)
    n, m, p = plant.nstates, plant.ninputs, plant.noutputs
    if exo.Cr.shape[-2] != p:
        kind = config["plant"]["kind"]
        outputs = {"gymnasium": "its observation", "python": "its step() output"}.get(kind, "rows of C")
        if config["reference"]["kind"] == "sinusoid":     # Cr = [1, 0], which the user never wrote
            raise ConfigError(f"reference: a sinusoid is one reference signal, but the {kind} plant has "
                              f"p = {p} outputs ({outputs}); track {p} signals with reference.kind: exosystem "
                              f"and a Cr of {p} rows, or give the plant one output")
        raise ConfigError(f"reference.Cr: gives a reference of size {exo.Cr.shape[-2]} but the plant "
                          f"has p = {p} outputs ({outputs})")
    cost = config["cost"]
    Q = _weight(cost["Q"], p, "cost.Q", like)
    R = _weight(cost["R"], m, "cost.R", like)
    gamma = torch.as_tensor(cost["gamma"], **like).reshape(-1)
    x0 = config["plant"].get("x0")
    if x0 is not None:
        x0 = batched(x0, 1, "plant.x0", like)
        check_shape(x0, (n,), "plant.x0", f"n = {n}")
    noise_sizes = list_sizes(config["noise"], ("measurement", "process"), "noise.")
    batch = common_batch({"plant": plant.batch, "reference": exo.batch, "cost.gamma": gamma.shape[0],
                           **({"plant.x0": x0.shape[0]} if x0 is not None else {}), **noise_sizes})
    if is_black_box(plant) and batch != plant.batch:
        raise ConfigError(f"plant: gives {plant.batch} episode(s) but other keys give {batch}; a "
                          f"{config['plant']['kind']} plant sets the episodes (plant.num_envs, or its batch)")
    servo = cost.get("formulation", "lqt") == "servo"
    if servo:
        _check_servo_config(config, plant)
    window = config["learner"]["window"]
    if window is None:                  # null: the model's observability index, written back
        model = build_plant(config["validation"], like, prefix="validation.")[0] \
            if is_black_box(plant) and config["validation"]["kind"] != "none" else plant
        window = config["learner"]["window"] = _default_window(model, exo, servo)
    # the episodes may come from cost.gamma, plant.x0 or noise lists: the problem broadcasts all
    if servo and is_black_box(plant):
        problem = black_box_servo_problem(plant, exo, Q, R, gamma, window, batch)
    elif servo:
        problem = servo_problem(plant, exo, Q, R, gamma, window, x0, batch=batch)
    else:
        problem = TrackingProblem(plant, exo, Q, R, gamma, window, x0, batch=batch)
    problem.validation = _validation_problem(config, plant, exo, Q, R, gamma, batch, like, servo)
    # the model's assumptions (observability, window, discount, stabilizability) were checked by
    # TrackingProblem itself (servo_problem: on the error system): the plant's, or the validation model's
    problem.noise = build_noise(config, batch, like)
    if config["learner"]["samples"] is None:      # null: see default_samples; written back
        config["learner"]["samples"] = default_samples(problem.nz)
    check_samples(config["learner"]["samples"], problem.nz)   # every method, as the learners do
    return problem


def _default_window(plant, exo: Exosystem, servo: bool) -> int:
    """``learner.window: null``: the observability index of the model (under servo: of its error
    system), at least 2; 2 for a plant without a model."""
    if is_black_box(plant):
        if servo:
            raise ConfigError("learner.window: a plant without a model (and no validation model) needs the "
                              "window set explicitly; under servo at least the observability index of the "
                              "error system (n + p d states, d the degree of the reference's minimal polynomial)")
        return 2
    A, B, C = plant.A, plant.B, plant.C
    if servo:
        batch = max(plant.batch, exo.batch)
        A, B, C = (M.expand(batch, -1, -1) for M in (A, B, C))
        check_servo(A, B, C, exo.F.expand(batch, -1, -1))
        A, _, C = error_system(A, B, C, minimal_polynomial(exo.F.expand(batch, -1, -1)))
    return default_window(A, C)


def _check_servo_config(config: dict, plant) -> None:
    """What the servo formulation cannot do (yet), refused before anything runs."""
    check_servo_method(config["learner"]["method"])


def check_servo_method(method: str) -> None:
    """The learners of the servo formulation; another one is one :class:`ConfigError` line."""
    if method in ("critic", "bptt"):
        raise ConfigError(f"cost.formulation: servo is learned by value_iteration, policy_iteration, hybrid or "
                          f"identify; learner.method {method} supports only cost.formulation: lqt")


def build_ground_truth(problem: TrackingProblem) -> GroundTruth | None:
    """H*, K* per episode (raises RiccatiError when no stabilizing solution exists); None for a
    plant without a model and no ``validation``."""
    model = model_problem(problem)
    return None if model is None else model.ground_truth()


def settings_from(cls, *sections: dict, **values):
    """The settings dataclass ``cls`` of a resolved config: each field from ``values`` or else the
    first of ``sections`` (resolved config sections) that has a key of its name, so that every
    default comes from the schema. A list becomes a tuple where the field's default is one."""
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in values:
            value = values[f.name]
        else:
            section = next((sec for sec in sections if f.name in sec), None)
            if section is None:
                raise KeyError(f"{cls.__name__}.{f.name}: no config key of that name in the sections given")
            value = section[f.name]
        kwargs[f.name] = tuple(value) if isinstance(f.default, tuple) and isinstance(value, list) else value
    return cls(**kwargs)


def learner_settings(config: dict) -> LearnerSettings:
    """``learner`` and ``learner.exploration``: the value-iteration family's settings."""
    lc = config["learner"]
    if lc["estimator"] == "iv" and lc["exploration"]["schedule"] == "bursts":
        raise ConfigError("learner.estimator: iv needs rows that follow each other on one trajectory "
                          "(window_start or every_step), not bursts; use learner.estimator: lstsq")
    return settings_from(LearnerSettings, lc, lc["exploration"])


def guard_settings(config: dict) -> GuardSettings:
    return settings_from(GuardSettings, config["learner"]["guard"])


def critic_settings(config: dict):
    """``learner.critic``, then ``learner`` and ``learner.exploration``, and the seed."""
    from ..baselines.critic import CriticSettings  # Lightning loads slowly
    lc = config["learner"]
    if lc["exploration"]["schedule"] == "bursts":
        raise ConfigError("learner.exploration.schedule: bursts is not supported by method critic; "
                          "use window_start or every_step")
    return settings_from(CriticSettings, lc["critic"], lc, lc["exploration"], seed=config["seed"])


def bptt_settings(config: dict) -> BPTTSettings:
    """``learner.bptt`` (its own ``tol``), then ``learner``, and the seed."""
    lc = config["learner"]
    return settings_from(BPTTSettings, lc["bptt"], lc, seed=config["seed"])


def _input_scale(value, problem: TrackingProblem) -> torch.Tensor:
    """``learner.exploration.input_scale`` as ``(batch, m)``: one number for every input, or one
    per input."""
    m = problem.plant.ninputs
    t = torch.as_tensor(value, dtype=problem.x0.dtype).reshape(-1)
    if t.numel() not in (1, m):
        raise ConfigError(f"learner.exploration.input_scale: gives {t.numel()} sizes but the plant has m = {m} "
                          "inputs; give one number or one per input")
    return t.expand(m).reshape(1, m).expand(problem.batch, m)


def build_probing(config: dict, problem: TrackingProblem) -> Probing:
    """The config's probing, checked first for persistency of excitation (:mod:`excitation`)."""
    ex = config["learner"]["exploration"]
    reference = problem.servo.exo if problem.servo is not None else problem.exo    # the user's reference
    scale = relative_scale(ex["scale"], reference) if ex["relative"] else ex["scale"]
    if ex["input_scale"] is not None:
        scale = ex["scale"] * _input_scale(ex["input_scale"], problem)
    K0 = config["learner"]["initial_gain"]
    check_excitation(ex["signal"], scale, problem.plant.ninputs, problem.exo, problem.window,
                     zero_initial_gain=K0 is None or not np.any(np.array(K0, dtype=float)))
    return Probing(ex["signal"], scale, problem.batch, problem.plant.ninputs,
                   seed=config["seed"], dtype=problem.x0.dtype, device=problem.x0.device,
                   episodes=problem.episodes)


def _own_episodes(t: torch.Tensor, problem: TrackingProblem) -> torch.Tensor:
    """A per-episode ``(sweep batch, ...)`` tensor cut to the episodes of ``problem`` where it
    is a shard or chunk of the sweep (:mod:`.episodes`); shared (one entry) or whole: unchanged."""
    if problem.episodes is None or t.shape[0] == 1 or t.shape[0] <= int(problem.episodes.max()):
        return t
    return t[problem.episodes.to(t.device)]


def initial_guess(config: dict, problem: TrackingProblem):
    """``H0 (batch, l, l)`` or None (zeros) and ``K0 (batch, m, nzp)`` or None (zeros)."""
    like = dict(dtype=problem.x0.dtype, device=problem.x0.device)
    l, m = problem.nz, problem.plant.ninputs
    K0 = config["learner"]["initial_gain"]
    if K0 is not None:
        K0 = _own_episodes(batched(K0, 2, "learner.initial_gain", like), problem)
        check_shape(K0, (m, problem.nzp), "learner.initial_gain",
                     f"m x (mN + pN + q) = {m} x {problem.nzp}")
        common_batch({"learner.initial_gain": K0.shape[0], "episodes": problem.batch})
        if K0.shape[0] not in (1, problem.batch):     # the episodes come from the plant
            raise ConfigError(f"learner.initial_gain: gives {K0.shape[0]} episodes but the plant gives "
                              f"{problem.batch}; one entry per episode or a single entry")
    H0 = config["learner"]["initial_kernel"]
    if H0 is not None:
        H0 = weight_matrix(torch.as_tensor(np.array(H0, dtype=float), **like), l)
        H0 = _own_episodes(H0 if H0.dim() == 3 else H0.unsqueeze(0), problem)
        check_shape(H0, (l, l), "learner.initial_kernel", f"l x l with l = mN + pN + q + m = {l}")
        if not torch.allclose(H0, H0.transpose(-1, -2)):
            raise ConfigError("learner.initial_kernel: must be symmetric")
        common_batch({"learner.initial_kernel": H0.shape[0], "episodes": problem.batch})
        if H0.shape[0] not in (1, problem.batch):     # the episodes come from the plant
            raise ConfigError(f"learner.initial_kernel: gives {H0.shape[0]} episodes but the plant gives "
                              f"{problem.batch}; one entry per episode or a single entry")
    return H0, K0


# -- the learners, by learner.method ----------------------------------------------------------
@dataclass(frozen=True)
class LearnerEntry:
    """``build(config, problem, probing)``: the learner of a resolved config (``probing``: None for
    the config's own); ``doc``: a few words for the config reference."""

    build: Callable[[dict, TrackingProblem, Probing | None], IterativeLearner]
    doc: str


# learner.method -> its entry; the schema's choices (config.METHODS) are these names, in order.
LEARNERS: dict[str, LearnerEntry] = {}


def register(name: str, doc: str, build=None):
    """``register("name", "what it is", build)``, or ``@register("name", "what it is")`` on a
    ``build(config, problem, probing=None)``; a learner of the value-iteration family needs one
    line: ``register("name", "what it is", kernel_builder(TheLearner))``."""
    def add(build):
        LEARNERS[name] = LearnerEntry(build, doc)
        return build
    return add if build is None else add(build)


def kernel_learner(cls, config: dict, problem: TrackingProblem, probing: Probing | None = None):
    """A Q-kernel learner (the driver with a rule), ``cls(problem, LearnerSettings, probing, H0=,
    K0=)``, guarded (:mod:`..learning.guard`) under the ``bursts`` schedule."""
    H0, K0 = initial_guess(config, problem)
    extra = {}
    if config["learner"]["exploration"]["schedule"] == "bursts":
        extra["guard_bound"] = guard_settings(config).bound(problem)
    probing = probing if probing is not None else build_probing(config, problem)
    return cls(problem, learner_settings(config), probing, H0=H0, K0=K0, **extra)


def kernel_builder(cls: type):
    """The builder of :func:`kernel_learner` for ``cls``."""
    return functools.partial(kernel_learner, cls)


register("value_iteration", "beta 0: one-step", kernel_builder(MultistepQLearner))


@register("policy_iteration", "needs a stabilizing initial_gain")
def _policy_iteration(config, problem, probing=None):
    _, K0 = initial_guess(config, problem)    # on the model side, like the observability check
    m, like = problem.plant.ninputs, dict(dtype=problem.x0.dtype, device=problem.x0.device)
    K_start = K0 if K0 is not None else torch.zeros(1, m, problem.nzp, **like)
    model = model_problem(problem)      # without a model (and no validation) the user vouches for K0
    if model is not None:
        check_stabilizing(model, K_start.expand(problem.batch, m, problem.nzp))
    return kernel_learner(PolicyIterationLearner, config, problem, probing)


register("identify", "ARX model + ARE", kernel_builder(IdentifyLearner))


@register("critic", "MLP actor-critic, Lightning")
def _critic(config, problem, probing=None):
    from ..baselines.critic import CriticLearner  # Lightning loads slowly
    _, K0 = initial_guess(config, problem)
    settings = critic_settings(config)
    if K0 is not None and not settings.linear_actor:
        raise ConfigError("learner.initial_gain: needs learner.critic.linear_actor: true (an MLP actor "
                          "starts at mu = 0)")
    probing = probing if probing is not None else build_probing(config, problem)
    return CriticLearner(problem, settings, probing, K0=K0, truth=problem.ground_truth())  # K*: logs only


@register("bptt", "gradient descent through the model")
def _bptt(config, problem, probing=None):
    _, K0 = initial_guess(config, problem)
    return BPTTLearner(problem, bptt_settings(config), K0=K0)


register("hybrid", "VI until the data show an admissible gain, then PI", kernel_builder(HybridLearner))


def build_learner(config: dict, problem: TrackingProblem, probing: Probing | None = None) -> IterativeLearner:
    """The learner named by ``learner.method`` (see :data:`LEARNERS`). ``probing``: use this
    instead of the config's (for instance one that records)."""
    method = config["learner"]["method"]
    if config["learner"]["estimator"] == "iv" and method not in IV_METHODS:
        raise ConfigError(f"learner.estimator: iv is the Bellman least squares of {', '.join(IV_METHODS)}; "
                          f"learner.method {method} does not use it (set learner.estimator: lstsq)")
    return LEARNERS[method].build(config, problem, probing)


# The learners whose Bellman least squares learner.estimator chooses.
IV_METHODS = ("value_iteration", "hybrid", "policy_iteration")
