"""A plant to and from python-control (the optional extra ``control``): a discrete
``control.StateSpace`` per episode, continuous ones discretized by zero-order hold. Used by
``LinearPlant.from_control`` and ``LinearPlant.to_control``; it needs nothing of the plant module
(so the plant imports it, and not the other way round)."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch

from ..errors import MsqlInputError
from ..extras import import_control
from .discretize import zero_order_hold

__all__ = ["matrices_from_control", "plant_to_control"]


def _names(prefix: str, count: int) -> list[str]:
    return [f"{prefix}[{i}]" for i in range(count)]


def _numpy(M: torch.Tensor) -> np.ndarray:
    return M.detach().to("cpu", torch.float64).numpy()


def _timebase(sys, index: int):
    """``0`` (continuous), ``True`` (discrete, period unspecified) or the period (a float)."""
    dt = sys.dt
    if dt is None:
        raise MsqlInputError(f"from_control: system {index} has no timebase (dt=None); build it with "
                             "dt=0 (continuous, then give T) or a discrete dt")
    if dt is True:
        return True
    dt = float(dt)
    if dt == 0.0:
        return 0
    if not math.isfinite(dt) or dt < 0.0:
        raise MsqlInputError(f"from_control: system {index} has dt = {dt}; expected 0, True or a period > 0")
    return dt


def _sampling_period(timebases: list, T) -> float | None:
    """The one sampling period of all systems (``None``: unspecified), or a clear refusal."""
    if T is not None:
        T = float(T)
        if not (math.isfinite(T) and T > 0.0):
            raise MsqlInputError(f"from_control: T = {T}; expected a sampling period > 0 (seconds)")
    periods = [(i, dt) for i, dt in enumerate(timebases) if dt is not True and dt != 0]
    for i, dt in periods:
        if T is not None and dt != T:
            raise MsqlInputError(f"from_control: T = {T} disagrees with system {i}'s dt = {dt}; "
                                 "leave T out for a discrete system, or give the same period")
        if dt != periods[0][1]:
            raise MsqlInputError(f"from_control: the systems' sampling periods differ (system "
                                 f"{periods[0][0]}: dt = {periods[0][1]}, system {i}: dt = {dt}); "
                                 "the episodes of one plant must share one dt")
    if T is None:
        continuous = [i for i, dt in enumerate(timebases) if dt is not True and dt == 0]
        if continuous:
            raise MsqlInputError(f"from_control: system {continuous[0]} is continuous (dt = 0); give T, "
                                 "the sampling period of its zero-order-hold discretization")
    return T if T is not None else (periods[0][1] if periods else None)


def matrices_from_control(systems, T: float | None = None, dtype=torch.float64, device=None):
    """``A (batch, n, n)``, ``B (batch, n, m)``, ``C (batch, p, n)`` and the sampling period of a
    :class:`~.plant.LinearPlant` with one episode per ``control.StateSpace`` in ``systems``.

    ``systems``: one StateSpace or a sequence of them, all with the same n, m, p and with D = 0
    (the method assumes y = C x). A discrete one is taken as it is; a continuous one (dt = 0)
    needs ``T`` and is discretized by zero-order hold (:func:`zero_order_hold`). The sampling
    periods must agree: between the discrete systems, and with ``T`` when both are given (dt =
    True, "discrete, period unspecified", agrees with any). The plant's ``sampling_period`` is
    that common period, or ``None`` when no system names one and ``T`` is not given.
    """
    control = import_control()
    systems = list(systems) if isinstance(systems, Sequence) else [systems]
    if not systems:
        raise MsqlInputError("from_control: no systems given")
    for i, sys in enumerate(systems):
        if not isinstance(sys, control.StateSpace):
            raise MsqlInputError(f"from_control: system {i} is a {type(sys).__name__}, not a "
                                 "control.StateSpace; convert it with control.ss(sys)")
    sizes = [(s.nstates, s.ninputs, s.noutputs) for s in systems]
    for i, size in enumerate(sizes):
        if size != sizes[0]:
            raise MsqlInputError(f"from_control: system {i} has (n, m, p) = {size} but system 0 has "
                                 f"{sizes[0]}; the episodes of one plant must share n, m and p")
        if np.any(np.asarray(systems[i].D) != 0):
            raise MsqlInputError(f"from_control: system {i} has a feedthrough D != 0; the method "
                                 "assumes y = C x, so D must be zero")
    timebases = [_timebase(s, i) for i, s in enumerate(systems)]
    period = _sampling_period(timebases, T)
    like = dict(dtype=dtype, device=device)
    As, Bs, Cs = [], [], []
    for i, (sys, dt) in enumerate(zip(systems, timebases)):
        A, B, C = (torch.as_tensor(np.asarray(M, dtype=np.float64), **like) for M in (sys.A, sys.B, sys.C))
        if not all(bool(torch.isfinite(M).all()) for M in (A, B, C)):
            raise MsqlInputError(f"from_control: system {i} has NaN or Inf in A, B or C")
        if dt is not True and dt == 0:
            A, B = (M[0] for M in zero_order_hold(A.unsqueeze(0), B.unsqueeze(0), period))
        As.append(A), Bs.append(B), Cs.append(C)
    return torch.stack(As), torch.stack(Bs), torch.stack(Cs), period


def _episode(batch: int, episode: int) -> int:
    if not -batch <= episode < batch:
        raise IndexError(f"episode {episode} out of range for {batch} episodes")
    return episode % batch


def _dt(dt):
    """python-control's timebase for a discrete system: the period, or True when unknown."""
    return True if dt is None else dt


def plant_to_control(plant, episode: int = 0, dt: float | None = None):
    """Episode ``episode`` of ``plant`` as a discrete ``control.StateSpace`` (D = 0).

    ``dt``: the sampling period; default the plant's (episode's) ``sampling_period``, and ``True``
    (discrete, period unspecified) when that is not known. Signals ``u[i]``, ``y[i]``, ``x[i]``.
    """
    control = import_control()
    b = _episode(plant.batch, episode)
    dt = _dt(dt if dt is not None else plant.period(b))
    A, B, C = (_numpy(M[b]) for M in (plant.A, plant.B, plant.C))
    return control.ss(A, B, C, np.zeros((C.shape[0], B.shape[1])), dt=dt, name="plant",
                      inputs=_names("u", B.shape[1]), outputs=_names("y", C.shape[0]),
                      states=_names("x", A.shape[0]))
