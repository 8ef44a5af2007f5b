"""The plant kinds of a config's ``plant.kind`` (and ``validation.kind``): one registry, like the learners'.

Each kind declares its config keys, how it is built and what the rest of the tool needs to know
of it, in one place: a new kind is one more call at the end of this module (the schema reads the
registry when :mod:`.config` is imported, so a call from outside after that is not seen)::

    register_plant_kind("my_kind", PlantKind(
        fields={"a": Field(as_float, 1.0, "a parameter")},
        build=lambda cfg, like, seed, prefix: (LinearPlant(...), None),
        model=True, doc="what it is"))

The schema (:mod:`.config`) takes its choices and keys from here; a kind with a ``model``
(matrices) is also a ``validation.kind``, gives the truth (H*, K*) and the closed-loop figures, and
is a truth for ``fit``; :attr:`PlantKind.period` is the sampling period ``export`` states, and
:attr:`PlantKind.unit` the output's unit on the tracking figure.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from ..system.plant import LinearPlant
from ..system.protocol import BlackBoxPlant, build_python_plant
from .arrays import batched, check_shape, common_batch, list_sizes
from .fields import (POS, Field, as_float, as_int, as_kwargs, as_kwargs_or_list, as_matrix_or_batch,
                     as_number_or_list, as_str, as_vector_or_batch, optional)

__all__ = ["PlantKind", "PLANT_KINDS", "register_plant_kind", "build_plant", "model_kinds", "black_box_kinds",
           "sampling_period", "config_period"]

PLANT_X0 = Field(optional(as_vector_or_batch), None, "initial plant state x[0] (zeros if omitted)")


@dataclass(frozen=True)
class PlantKind:
    """One ``plant.kind``.

    ``fields``: its config keys (:class:`~.fields.Field`); ``build(cfg, like, seed, prefix) ->
    (plant, T)``: the plant of a resolved section (``like``: dtype and device; ``seed``: a
    Gymnasium env's first reset; ``prefix``: ``"plant."`` or ``"validation."`` for the messages)
    and its sampling period ``(batch,)`` or None; ``model``: the plant has matrices (a
    :class:`LinearPlant`), else it is seen only through reset/step; ``period(cfg, episode)``: the
    sampling period of an episode in seconds, or None; ``unit``: the output's unit.
    """

    fields: dict
    build: Callable
    model: bool
    doc: str
    period: Callable[[dict, int], float | None] = lambda cfg, episode: None
    unit: str = ""


# plant.kind -> its entry; the schema's choices are these names, in order.
PLANT_KINDS: dict[str, PlantKind] = {}


def register_plant_kind(name: str, kind: PlantKind) -> PlantKind:
    """Add ``kind`` as ``plant.kind: name`` (and ``validation.kind`` where it has a model)."""
    PLANT_KINDS[name] = kind
    return kind


def model_kinds() -> tuple[str, ...]:
    """The kinds with matrices: a truth, a validation model."""
    return tuple(k for k, v in PLANT_KINDS.items() if v.model)


def black_box_kinds() -> tuple[str, ...]:
    """The kinds seen only through reset/step (no model)."""
    return tuple(k for k, v in PLANT_KINDS.items() if not v.model)


def build_plant(cfg: dict, like, seed: int = 0, prefix: str = "plant.") -> tuple[object, torch.Tensor | None]:
    """The plant of config section ``cfg`` (plant or validation) and its sampling period (or None)."""
    return PLANT_KINDS[cfg["kind"]].build(cfg, like, seed, prefix)


def _entry(value, episode: int):
    """A config value that may be a list with one entry per episode (or one, shared)."""
    if isinstance(value, list):
        return value[episode] if len(value) > 1 else value[0]
    return value


def sampling_period(cfg: dict, episode: int = 0) -> float | None:
    """The sampling period of episode ``episode`` of a plant or validation section (None: none)."""
    kind = PLANT_KINDS.get(cfg.get("kind"))
    return None if kind is None else kind.period(cfg, episode)


def config_period(config: dict) -> float | None:
    """The one sampling period of a config, in seconds: its plant kind's (None where the episodes
    are given a list of them), else the sinusoid reference's ``T``, else None."""
    plant = config["plant"]
    if isinstance(plant.get("T"), list):
        return None
    T = sampling_period(plant)
    T = T if T is not None else (config.get("reference") or {}).get("T")
    return float(T) if isinstance(T, (int, float)) else None


def _period_T(cfg: dict, episode: int) -> float:
    return float(_entry(cfg["T"], episode))


# -- plants with a model ------------------------------------------------------------------------
def _matrices(names: tuple[str, str, str], cfg: dict, prefix: str, like):
    A, B, C = (batched(cfg[k], 2, f"{prefix}{k}", like) for k in names)
    n = A.shape[-1]
    check_shape(A, (n, n), prefix + names[0], "square, n x n")
    m, p = B.shape[-1], C.shape[-2]
    check_shape(B, (n, m), prefix + names[1], f"n rows, n = {n} from {names[0]}")
    check_shape(C, (p, n), prefix + names[2], f"n columns, n = {n} from {names[0]}")
    common_batch({prefix + k: t.shape[0] for k, t in zip(names, (A, B, C))})
    return A, B, C


def _state_space(cfg, like, seed, prefix):
    return LinearPlant(*_matrices(("A", "B", "C"), cfg, prefix, like)), None


def _continuous(cfg, like, seed, prefix):
    A, B, C = _matrices(("Ac", "Bc", "C"), cfg, prefix, like)
    T = torch.as_tensor([cfg["T"]], **like)
    return LinearPlant.from_continuous(A, B, C, T), T


def _ups_inverter(cfg, like, seed, prefix):
    common_batch(list_sizes(cfg, ("Lf", "Cf", "r", "Ro", "T"), prefix))
    plant = LinearPlant.ups_inverter(cfg["Lf"], cfg["Cf"], cfg["r"], cfg["Ro"], cfg["T"], **like)
    return plant, torch.as_tensor(cfg["T"], **like).reshape(-1)


register_plant_kind("state_space", PlantKind(fields={
    "A": Field(as_matrix_or_batch, doc="discrete A (n, n), or a list of them"),
    "B": Field(as_matrix_or_batch, doc="discrete B (n, m), or a list of them"),
    "C": Field(as_matrix_or_batch, doc="C (p, n), or a list of them"),
    "x0": PLANT_X0,
}, build=_state_space, model=True, doc="discrete matrices A, B, C"))

register_plant_kind("continuous", PlantKind(fields={
    "Ac": Field(as_matrix_or_batch, doc="continuous A (n, n), or a list"),
    "Bc": Field(as_matrix_or_batch, doc="continuous B (n, m), or a list"),
    "C": Field(as_matrix_or_batch, doc="C (p, n), or a list"),
    "T": Field(as_float, doc="sampling period in seconds (zero-order hold)", bounds=POS),
    "x0": PLANT_X0,
}, build=_continuous, model=True, doc="continuous matrices, sampled by zero-order hold", period=_period_T))

register_plant_kind("ups_inverter", PlantKind(fields={
    "Lf": Field(as_number_or_list, 3.56e-3, "filter inductance, H", bounds=POS),
    "Cf": Field(as_number_or_list, 9.92e-6, "filter capacitance, F", bounds=POS),
    "r": Field(as_number_or_list, 0.4, "inductor resistance, ohm", bounds=(0.0, float("inf"), False, True)),
    "Ro": Field(as_number_or_list, 50.0, "load resistance, ohm", bounds=POS),
    "T": Field(as_number_or_list, 1e-4, "sampling period, s", bounds=POS),
    "x0": PLANT_X0,
}, build=_ups_inverter, model=True, doc="the paper's inverter", period=_period_T, unit="V"))


# -- plants without a model (torch_msql.system.protocol) -----------------------------------------
def _gymnasium(cfg, like, seed, prefix):
    from ..system.gym_plant import build_gym_plant    # gymnasium: an optional extra
    inner = build_gym_plant(cfg["env"], cfg["kwargs"], cfg["num_envs"], seed, **like)
    return BlackBoxPlant(inner, name="plant.env", **like), None


def _python(cfg, like, seed, prefix):
    return BlackBoxPlant(build_python_plant(cfg["target"], cfg["kwargs"]), name="plant.target", **like), None


register_plant_kind("gymnasium", PlantKind(fields={
    "env": Field(as_str, doc="'module:Class' (or a factory, which may return a VectorEnv) or a registered "
                 "Gymnasium id; observation = y, action = u, reward ignored"),
    "kwargs": Field(as_kwargs_or_list, {}, "keyword arguments of the env, or a list of them (one env each)"),
    "num_envs": Field(optional(as_int), None, "envs stepped together, one episode each (null: the length "
                      "of a kwargs list, else 1)", bounds=(1, float("inf"), False, True)),
}, build=_gymnasium, model=False, doc="a Gymnasium env"))

register_plant_kind("python", PlantKind(fields={
    "target": Field(as_str, doc="'module:factory' returning a batched plant with batch, ninputs, noutputs, "
                    "reset() -> y (batch, p), step(u (batch, m)) -> y or (y, u_applied), optional "
                    "save()/restore(s)"),
    "kwargs": Field(as_kwargs, {}, "keyword arguments of the factory"),
}, build=_python, model=False, doc="a batched simulator of your own"))
