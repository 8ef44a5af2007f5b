"""Conversions to and from python-control (the optional extra ``control``).

- :func:`plant_from_control` / :func:`plant_to_control` (also ``LinearPlant.from_control`` and
  ``LinearPlant.to_control``): a discrete ``control.StateSpace`` per episode, continuous ones
  discretized by zero-order hold.
- :func:`exosystem_to_control`: the reference generator, no inputs, outputs ``[w; r]``.
- :func:`controller_to_control`: a gain ``u = -K zp`` as a discrete ``StateSpace`` whose state
  is the window, with :func:`controller_state` giving that state from a project window;
  :func:`controller_matrices`: its matrices in numpy, without python-control.

Timing convention of the exported controller (the same as :meth:`TrackingProblem.step`): at
sample k the controller's inputs are y[k] = C x[k] and w[k]; its state holds only past samples,

    s[k] = [ubar; ybar; wbar] = [u[k-1]; ...; u[k-N]; y[k-1]; ...; y[k-N]; w[k-1]; ...; w[k-N]]

(each block newest first, as :class:`Window` keeps them, flattened sample by sample), and

    u[k] = -K zp[k],  zp[k] = [ubar; ybar; w[k-N]]           (output: D = 0, strictly proper)
    s[k+1] = s[k] shifted by one sample, with u[k], y[k], w[k] put in front.

So u[k] does not depend on y[k] or w[k]: no algebraic loop when the loop is closed, and closing
it with the plant and :func:`exosystem_to_control` repeats the project's own closed loop sample
by sample from the same state (x[k], w[k] and the window).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from ..errors import MsqlInputError
from .exosystem import Exosystem
from ..extras import import_control
from .plant import LinearPlant
from .plant_control import _dt, _episode, _names, _numpy, plant_to_control
from .reconstruction import Window

__all__ = ["import_control", "plant_from_control", "plant_to_control", "exosystem_to_control",
           "controller_to_control", "controller_matrices", "ControllerMatrices", "controller_state"]

def plant_from_control(systems, T: float | None = None, dtype=torch.float64, device=None) -> LinearPlant:
    """:meth:`LinearPlant.from_control` (:func:`.plant_control.matrices_from_control`)."""
    return LinearPlant.from_control(systems, T, dtype=dtype, device=device)


def exosystem_to_control(exo: Exosystem, episode: int = 0, dt: float | None = None):
    """Episode ``episode`` of the reference generator as a discrete ``control.StateSpace``.

    No inputs; state ``w`` (start it from ``w0``, or from the project's ``LoopState.w``);
    outputs ``[w; r]`` named ``w[i]`` (for the controller) and ``r[i] = (Cr w)[i]``.
    """
    control = import_control()
    b = _episode(exo.batch, episode)
    F, Cr = _numpy(exo.F[b]), _numpy(exo.Cr[b])
    q, p = F.shape[0], Cr.shape[0]
    return control.ss(F, np.zeros((q, 0)), np.vstack([np.eye(q), Cr]), np.zeros((q + p, 0)), dt=_dt(dt),
                      name="exosystem", outputs=_names("w", q) + _names("r", p), states=_names("w", q))


class ControllerMatrices(NamedTuple):
    """The exported controller without python-control: ``s[k+1] = A s[k] + B [y[k]; w[k]]``,
    ``u[k] = C s[k] + D [y[k]; w[k]]`` (D = 0), with its signal names."""

    A: np.ndarray             # (N (m + p + q), N (m + p + q))
    B: np.ndarray             # (N (m + p + q), p + q)
    C: np.ndarray             # (m, N (m + p + q))
    D: np.ndarray             # (m, p + q), zeros
    inputs: list[str]         # y[0..p-1], w[0..q-1]
    outputs: list[str]        # u[0..m-1]
    states: list[str]         # u[k-1][0], ..., w[k-N][q-1]


def controller_to_control(K: torch.Tensor, window: int, noutputs: int, nexo: int, episode: int = 0,
                          dt: float | None = None, internal_model=None):
    """The policy ``u = -K zp`` as a discrete ``control.StateSpace`` (timing: module docstring).

    ``K (batch, m, nzp)`` or ``(m, nzp)`` with ``nzp = (m + p) N + q``; ``window`` N,
    ``noutputs`` p, ``nexo`` q. Inputs ``y[i]`` (p) then ``w[i]`` (q), output ``u[i]`` (m),
    state the window ``[ubar; ybar; wbar]`` (``N (m + p + q)``, see :func:`controller_state`).
    ``dt``: the sampling period (default ``True``, unspecified). ``internal_model``: ``(a (d,),
    Cr (p, q))`` for a gain of the servo formulation (``nzp = (m + p) N``, on the window of past v
    and e): the same inputs and output, the internal model inside (:func:`.servo.servo_controller`).
    """
    control = import_control()
    M = controller_matrices(K, window, noutputs, nexo, episode, internal_model)
    return control.ss(M.A, M.B, M.C, M.D, dt=_dt(dt), name="controller",
                      inputs=M.inputs, outputs=M.outputs, states=M.states)


def controller_matrices(K: torch.Tensor, window: int, noutputs: int, nexo: int,
                        episode: int = 0, internal_model=None) -> ControllerMatrices:
    """:func:`controller_to_control`'s matrices and names, in numpy (no python-control needed)."""
    K = K if K.dim() == 3 else K.unsqueeze(0)
    m, nzp = K.shape[-2:]
    N, p, q = window, noutputs, nexo
    if internal_model is not None:
        return _servo_matrices(K[_episode(K.shape[0], episode)], N, *internal_model)
    if nzp != (m + p) * N + q:
        raise MsqlInputError(f"controller: K has {nzp} columns but (m + p) N + q = ({m} + {p}) {N} + {q} "
                             f"= {(m + p) * N + q}; check window, noutputs and nexo")
    Kb = _numpy(K[_episode(K.shape[0], episode)])
    ou, oy, ow = 0, N * m, N * (m + p)                   # offsets of ubar, ybar, wbar in s
    ns = N * (m + p + q)
    select = np.zeros((nzp, ns))                         # zp = select s
    select[:ow, :ow] = np.eye(ow)
    select[ow:, ow + (N - 1) * q:] = np.eye(q)
    Cc = -Kb @ select                                    # u[k] = Cc s[k]
    Ac, Bc = np.zeros((ns, ns)), np.zeros((ns, p + q))
    Ac[ou:ou + m] = Cc                                   # ubar's newest sample is u[k]
    for offset, size, column in ((ou, m, None), (oy, p, 0), (ow, q, p)):
        block = np.eye((N - 1) * size)
        Ac[offset + size:offset + N * size, offset:offset + (N - 1) * size] = block   # shift by one
        if column is not None:                           # y[k], w[k] come in from the inputs
            Bc[offset:offset + size, column:column + size] = np.eye(size)
    states = [f"{s}[k-{j + 1}][{i}]" for s, size in (("u", m), ("y", p), ("w", q))
              for j in range(N) for i in range(size)]
    return ControllerMatrices(Ac, Bc, Cc, np.zeros((m, p + q)), _names("y", p) + _names("w", q),
                              _names("u", m), states)


def _servo_matrices(K: torch.Tensor, window: int, a, Cr) -> ControllerMatrices:
    """The servo controller of ``K (m, (m + p) N)`` with phi's ``a (d,)`` and ``Cr (p, q)``."""
    from .servo import servo_controller, servo_state_names       # servo imports the problem
    K = torch.as_tensor(_numpy(torch.as_tensor(K)))
    a, Cr = (torch.as_tensor(np.asarray(v, dtype=np.float64)) for v in (a, Cr))
    Ac, Bc, Cc = (_numpy(M[0]) for M in servo_controller(K.unsqueeze(0), window, a.reshape(1, -1),
                                                         Cr.reshape(1, *Cr.shape[-2:])))
    m, p, q = K.shape[0], Cr.shape[-2], Cr.shape[-1]
    return ControllerMatrices(Ac, Bc, Cc, np.zeros((m, p + q)), _names("y", p) + _names("w", q),
                              _names("u", m), servo_state_names(window, m, p, a.shape[-1]))


def controller_state(window: Window, episode: int = 0) -> np.ndarray:
    """The exported controller's state ``(N (m + p + q),)`` for a project window (``ubar
    (batch, N, m)``, ``ybar (batch, N, p)``, ``wbar (batch, N, q)``, for example
    ``LoopState.window`` after :func:`~torch_msql.system.evaluation.warm_start`)."""
    b = _episode(window.ubar.shape[0], episode)
    return np.concatenate([_numpy(part[b]).reshape(-1) for part in window])
