"""The unknown plant: a batch of discrete-time linear systems x[k+1] = A x[k] + B u[k], y = C x.

Each episode (batch element) has its own matrices. Shapes, batch first:
``A (batch, n, n)``, ``B (batch, n, m)``, ``C (batch, p, n)``; states ``x (batch, *S, n)`` where
``*S`` are extra parallel dimensions (for example the rows of a least-squares problem).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError
from .discretize import zero_order_hold
from .plant_control import matrices_from_control, plant_to_control

__all__ = ["LinearPlant", "zero_order_hold", "ups_inverter_continuous", "batched_matvec", "common_period",
           "WORKING_DTYPES", "as_floating", "common_dtype"]

# The dtypes the method computes in: float64 (the default), or float32 where asked for throughout.
WORKING_DTYPES = (torch.float64, torch.float32)


def _as_tensor(value, name: str) -> torch.Tensor:
    """A tensor as it is; numbers, NumPy arrays and nested lists as float64 (torch would make a
    list float32); anything else that is not a number (a string, an object) refused."""
    if isinstance(value, torch.Tensor):
        return value
    arr = np.asarray(value)
    if arr.dtype.kind not in "iuf":
        raise ConfigError(f"{name}: expected numbers, got {type(value).__name__} {value!r}"[:200])
    return torch.as_tensor(arr.astype(np.float64))


def common_dtype(*dtypes: torch.dtype) -> torch.dtype:
    """The dtype several inputs are computed in: the widest of them (torch's type promotion, so
    float32 with float64 is float64), float64 for integers."""
    dtype = functools.reduce(torch.promote_types, dtypes)
    return dtype if dtype.is_floating_point else torch.float64


def as_floating(names: tuple[str, ...], *values, dtype: torch.dtype | None = None) -> list[torch.Tensor]:
    """``values`` (tensors or array-likes) as tensors of one working dtype: ``dtype``, or else
    :func:`common_dtype` of theirs. float16, bfloat16 and complex are refused (:class:`ConfigError`
    naming the argument of ``names``): the method's least squares need float64 (or float32)."""
    tensors = [_as_tensor(v, name) for v, name in zip(values, names)]
    for t, name in zip(tensors, names):
        if t.is_complex() or (t.is_floating_point() and t.dtype not in WORKING_DTYPES):
            raise ConfigError(f"{name}: dtype {t.dtype} is not supported; torch_msql computes in float64 "
                              "(the default) or float32: convert it, for example with .double()")
    dtype = dtype or common_dtype(*(t.dtype for t in tensors))
    return [t.to(dtype) for t in tensors]


def batched_matvec(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``M (batch, r, c)`` times ``v (batch, *S, c)`` -> ``(batch, *S, r)``, episode by episode."""
    batch, *extra, c = v.shape
    # math.prod, not -1: with c = 0 (no exosystem state, the servo formulation) -1 is ambiguous
    out = torch.einsum("brc,bsc->bsr", M, v.reshape(batch, math.prod(extra), c))
    return out.reshape(batch, *extra, M.shape[-2])


def common_period(T, batch: int) -> float | tuple[float, ...]:
    """The sampling period of ``batch`` episodes from ``T`` (scalar or ``(batch,)``): one float when
    the episodes share it, else a tuple with one per episode."""
    T = T.detach().cpu() if isinstance(T, torch.Tensor) else torch.as_tensor(T, dtype=torch.float64)
    values = [float(v) for v in T.reshape(-1).expand(batch)]
    return values[0] if all(v == values[0] for v in values) else tuple(values)


def _as_batch(values, dtype, device, name: str = "value") -> torch.Tensor:
    return _as_tensor(values, name).to(dtype=dtype, device=device).reshape(-1)


def ups_inverter_continuous(Lf, Cf, r, Ro, dtype=torch.float64, device=None):
    """Continuous model of the paper's single-phase UPS inverter (states v_o, i_L; output v_o).

    Any parameter may be a scalar or a sequence; sequences of length ``batch`` give one episode
    per value and scalars are shared. Returns ``Ac (batch, 2, 2)``, ``Bc (batch, 2, 1)``,
    ``C (batch, 1, 2)``.
    """
    params = [_as_batch(v, dtype, device, name) for v, name in zip((Lf, Cf, r, Ro), ("Lf", "Cf", "r", "Ro"))]
    Lf, Cf, r, Ro = torch.broadcast_tensors(*params)
    batch = Lf.shape[0]
    Ac = torch.stack(
        [torch.stack([-1.0 / (Ro * Cf), 1.0 / Cf], -1), torch.stack([-1.0 / Lf, -r / Lf], -1)], -2
    )
    Bc = torch.stack([torch.zeros_like(Lf), 1.0 / Lf], -1).unsqueeze(-1)
    C = torch.tensor([[1.0, 0.0]], dtype=dtype, device=device).expand(batch, 1, 2).clone()
    return Ac, Bc, C


class LinearPlant(nn.Module):
    """A batch of discrete LTI plants ``x[k+1] = A x[k] + B u[k]``, ``y[k] = C x[k]``.

    Differentiable in the state, the input and the matrices. The matrices may be tensors or
    array-likes (NumPy arrays, nested lists: float64). They are converted to one dtype, the
    widest of theirs (float32 with float64: float64); float16, bfloat16 and complex are refused.
    A matrix without the batch dimension (or with a batch of one) is shared by every episode;
    the batch is the largest of the three.

    Parameters
    ----------
    A : torch.Tensor or array_like
        ``(batch, n, n)`` or ``(n, n)`` (shared by a batch of one).
    B : torch.Tensor or array_like
        ``(batch, n, m)`` or ``(n, m)``.
    C : torch.Tensor or array_like
        ``(batch, p, n)`` or ``(p, n)``.

    Attributes
    ----------
    sampling_period : float or tuple of float or None
        Seconds, where known (:meth:`from_continuous`, :meth:`ups_inverter`, :meth:`from_control`):
        one float, or a tuple with one per episode when the episodes' periods differ; None for
        plain matrices.

    Raises
    ------
    ValueError
        The shapes do not fit (n differs between ``A``, ``B`` and ``C``).
    ConfigError
        A matrix is not numeric, or of a dtype the method does not compute in (float16,
        bfloat16, complex).
    """

    def __init__(self, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor):
        super().__init__()
        A, B, C = as_floating(("A", "B", "C"), A, B, C)       # one dtype (see as_floating)
        A, B, C = (M if M.dim() == 3 else M.unsqueeze(0) for M in (A, B, C))
        batch = max(A.shape[0], B.shape[0], C.shape[0])
        A, B, C = (M.expand(batch, *M.shape[1:]).clone() for M in (A, B, C))
        n = A.shape[-1]
        if A.shape[-2:] != (n, n) or B.shape[-2] != n or C.shape[-1] != n:
            raise ValueError(
                f"plant shapes do not fit: A {tuple(A.shape)}, B {tuple(B.shape)}, C {tuple(C.shape)}"
            )
        self.register_buffer("A", A)
        self.register_buffer("B", B)
        self.register_buffer("C", C)

    @classmethod
    def from_continuous(cls, Ac, Bc, C, T) -> "LinearPlant":
        """Discretize ``(Ac, Bc)`` by zero-order hold with sampling period ``T``.

        ``T`` (seconds; scalar or one per episode) is kept as :attr:`sampling_period`. Tensors or
        array-likes (NumPy, lists), converted to one dtype as :class:`LinearPlant` does.

        Parameters
        ----------
        Ac : torch.Tensor or array_like
            ``(batch, n, n)`` or ``(n, n)``: the continuous state matrix.
        Bc : torch.Tensor or array_like
            ``(batch, n, m)`` or ``(n, m)``: the continuous input matrix.
        C : torch.Tensor or array_like
            ``(batch, p, n)`` or ``(p, n)``: the output matrix (the same in discrete time).
        T : float or torch.Tensor or array_like
            Scalar or ``(batch,)``: the sampling period in seconds (it does not widen the dtype).

        Returns
        -------
        LinearPlant
            ``A (batch, n, n)``, ``B (batch, n, m)``, ``C (batch, p, n)``, with its
            :attr:`sampling_period`.

        Raises
        ------
        ValueError
            The shapes do not fit.
        ConfigError
            A matrix or ``T`` is not numeric, or of an unsupported dtype.
        """
        Ac, Bc, C = as_floating(("Ac", "Bc", "C"), Ac, Bc, C)
        (T,) = as_floating(("T",), T, dtype=Ac.dtype)         # a float T does not widen the plant
        Ac, Bc = (M if M.dim() == 3 else M.unsqueeze(0) for M in (Ac, Bc))
        batch = max(Ac.shape[0], Bc.shape[0])
        A, B = zero_order_hold(
            Ac.expand(batch, *Ac.shape[1:]), Bc.expand(batch, *Bc.shape[1:]), T
        )
        plant = cls(A, B, C)
        plant.sampling_period = common_period(T, plant.batch)
        return plant

    @classmethod
    def ups_inverter(cls, Lf=3.56e-3, Cf=9.92e-6, r=0.4, Ro=50.0, T=1e-4,
                     dtype=torch.float64, device=None) -> "LinearPlant":
        """The paper's single-phase UPS inverter (states v_o, i_L; output v_o), discretized.

        Any parameter may be a list (one episode per value); scalars are shared by the episodes.
        The continuous model is discretized by zero-order hold (:meth:`from_continuous`).

        Parameters
        ----------
        Lf : float or array_like
            Scalar or ``(batch,)``: the filter inductance in H.
        Cf : float or array_like
            Scalar or ``(batch,)``: the filter capacitance in F.
        r : float or array_like
            Scalar or ``(batch,)``: the inductor's series resistance in ohm.
        Ro : float or array_like
            Scalar or ``(batch,)``: the load resistance in ohm.
        T : float or array_like
            Scalar or ``(batch,)``: the sampling period in seconds.
        dtype : torch.dtype
            Of the matrices (default float64).
        device : torch.device or str, optional
            Of the matrices (default the CPU).

        Returns
        -------
        LinearPlant
            n = 2, m = 1, p = 1: ``A (batch, 2, 2)``, ``B (batch, 2, 1)``, ``C (batch, 1, 2)``,
            with its :attr:`sampling_period`.

        Raises
        ------
        ConfigError
            A parameter is not numeric.
        """
        Ac, Bc, C = ups_inverter_continuous(Lf, Cf, r, Ro, dtype=dtype, device=device)
        T = torch.broadcast_to(_as_batch(T, dtype, device, "T"), (Ac.shape[0],))
        return cls.from_continuous(Ac, Bc, C, T)

    @property
    def batch(self) -> int:
        """The number of episodes."""
        return self.A.shape[0]

    @property
    def nstates(self) -> int:
        """n, the state dimension."""
        return self.A.shape[-1]

    @property
    def ninputs(self) -> int:
        """m, the input dimension."""
        return self.B.shape[-1]

    @property
    def noutputs(self) -> int:
        """p, the output dimension."""
        return self.C.shape[-2]

    def output(self, x: torch.Tensor) -> torch.Tensor:
        """The measured output ``y = C x``.

        Parameters
        ----------
        x : torch.Tensor
            ``(batch, *S, n)``: states (``*S``: any extra parallel dimensions).

        Returns
        -------
        torch.Tensor
            ``y (batch, *S, p)``.
        """
        return batched_matvec(self.C, x)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One step, ``x_next = A x + B u``.

        Parameters
        ----------
        x : torch.Tensor
            ``(batch, *S, n)``: states.
        u : torch.Tensor
            ``(batch, *S, m)``: inputs.

        Returns
        -------
        torch.Tensor
            ``x_next (batch, *S, n)``.
        """
        return batched_matvec(self.A, x) + batched_matvec(self.B, u)

    # -- python-control (optional extra ``control``; see system/plant_control.py) ------------------
    # seconds, where known (from_continuous, ups_inverter, from_control): one float, or a tuple with
    # one per episode when the episodes' periods differ; None for plain matrices
    sampling_period: float | tuple[float, ...] | None = None

    def period(self, episode: int = 0) -> float | None:
        """The sampling period of episode ``episode`` (None when not known).

        Parameters
        ----------
        episode : int
            The episode's index in the batch.

        Returns
        -------
        float or None
            Seconds, or None when not known.
        """
        T = self.sampling_period
        return T[episode] if isinstance(T, tuple) else T

    @classmethod
    def from_control(cls, systems, T: float | None = None, dtype=torch.float64, device=None) -> "LinearPlant":
        """One episode per ``control.StateSpace`` (one or a list; same n, m, p; D = 0).

        A discrete system is taken as it is; a continuous one (dt = 0) needs ``T`` and is
        discretized by zero-order hold; differing periods are refused. Needs python-control
        (the extra ``control``).

        Parameters
        ----------
        systems : control.StateSpace or sequence of control.StateSpace
            One system per episode, all with the same n, m, p and with D = 0.
        T : float, optional
            The sampling period in seconds for continuous systems; where given with discrete
            ones it must agree with their dt.
        dtype : torch.dtype
            Of the matrices (default float64).
        device : torch.device or str, optional
            Of the matrices (default the CPU).

        Returns
        -------
        LinearPlant
            ``A (batch, n, n)``, ``B (batch, n, m)``, ``C (batch, p, n)`` with batch the number of
            systems; :attr:`sampling_period` the common period (None where none is known).

        Raises
        ------
        MsqlInputError
            python-control is not installed; a system is not a ``StateSpace``, has D != 0, NaN or
            Inf, other sizes than the first or no timebase; the periods disagree; a continuous
            system without ``T``.
        """
        A, B, C, period = matrices_from_control(systems, T, dtype=dtype, device=device)
        plant = cls(A, B, C)
        plant.sampling_period = period
        return plant

    def to_control(self, episode: int = 0, dt: float | None = None):
        """Episode ``episode`` as a discrete ``control.StateSpace`` (D = 0).

        Signals ``u[i]``, ``y[i]``, ``x[i]``. Needs python-control (the extra ``control``).

        Parameters
        ----------
        episode : int
            The episode's index in the batch (negative counts from the end).
        dt : float, optional
            The sampling period; default the episode's :attr:`sampling_period`, ``True``
            (discrete, period unspecified) when that is unknown.

        Returns
        -------
        control.StateSpace
            The episode's ``(A (n, n), B (n, m), C (p, n), D = 0)``.

        Raises
        ------
        MsqlInputError
            python-control is not installed.
        IndexError
            ``episode`` is out of range.
        """
        return plant_to_control(self, episode, dt)
