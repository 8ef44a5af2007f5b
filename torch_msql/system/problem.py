"""A tracking problem: plant, exosystem, window, weights and discount, as one torch module.

It owns the closed loop's step (the utility U = e'Qe + u'Ru and the window update) so that the
learners, the evaluation and the differentiable baselines all simulate the same thing.
"""

from __future__ import annotations

import contextlib
from typing import Callable, NamedTuple

import torch
from torch import nn

from ..errors import MsqlInputError, PlantError
from .assumptions import check_assumptions
from .exosystem import Exosystem
from .plant import LinearPlant, batched_matvec, common_dtype
from .protocol import is_black_box
from .reconstruction import Window, WindowedReconstruction, default_window
from .riccati import GroundTruth, ground_truth

__all__ = ["LoopState", "TrackingProblem", "WindowSizes", "StepHook", "stack_states", "weight_matrix",
           "applied_input"]


class LoopState(NamedTuple):
    """The simulator's state at step k: the plant's state, the reference's and the window.

    Only ``window`` and ``w`` are visible to a learner.

    Attributes
    ----------
    x : torch.Tensor
        ``(batch, *S, n)``: the plant's state (a black-box plant's: its last measured
        ``y (batch, p)``).
    w : torch.Tensor
        ``(batch, *S, q)``: the exosystem's state.
    window : Window
        The last N samples, ``ubar (batch, *S, N, m)``, ``ybar (batch, *S, N, p)``,
        ``wbar (batch, *S, N, q)``.
    """

    x: torch.Tensor
    w: torch.Tensor
    window: Window


def stack_states(states: list[LoopState], dim: int = 1) -> LoopState:
    """Stack a list of states along a new dimension ``dim`` (for example time)."""
    return LoopState(
        torch.stack([s.x for s in states], dim),
        torch.stack([s.w for s in states], dim),
        Window(*(torch.stack([getattr(s.window, f) for s in states], dim) for f in Window._fields)),
    )


def applied_input(state: LoopState) -> torch.Tensor:
    """The input of the step that led to ``state`` (the newest in its window), ``(batch, *S, m)``:
    the plant's applied input where it differs from the command (saturation), and whatever a
    step hook sent in place of the caller's (the guard's safe gain, the load step)."""
    return state.window.ubar[..., 0, :]


def weight_matrix(W: torch.Tensor, size: int) -> torch.Tensor:
    """A scalar ``W`` means ``W`` times the ``(size, size)`` identity; a matrix (or a batch of
    them) stays as it is."""
    return W * torch.eye(size, dtype=W.dtype, device=W.device) if W.dim() == 0 else W


# A hook on TrackingProblem.step: hook(state, u, noisy, step) -> (next state, U, e), where
# step(state, u, noisy) runs the rest of the chain (the hooks added before it, then the plant).
# A hook may observe (the trace), change u (the guard) or run another plant (the load step).
StepHook = Callable[..., tuple]


class WindowSizes:
    """The sizes a problem reads off its windowed reconstruction ``recon`` and ``plant``: shared by
    :class:`TrackingProblem` and the problem of recorded data (:mod:`torch_msql.learning.recorded`)."""

    @property
    def window(self) -> int:
        return self.recon.window

    @property
    def nzp(self) -> int:
        return self.recon.nzp

    @property
    def nz(self) -> int:
        """l = mN + pN + q + m, the length of z = [zp; u]."""
        return self.recon.nzp + self.plant.ninputs


def _one_dtype(plant, exo):
    """``plant`` and ``exo`` in one working dtype (see :class:`TrackingProblem`)."""
    if is_black_box(plant):
        dtype = plant.dtype
    else:
        dtype = common_dtype(plant.A.dtype, exo.F.dtype)
        if plant.A.dtype != dtype:
            period = plant.sampling_period
            plant = LinearPlant(plant.A.to(dtype), plant.B.to(dtype), plant.C.to(dtype))
            plant.sampling_period = period
    if exo.F.dtype != dtype:
        exo = Exosystem(exo.F.to(dtype), exo.w0.to(dtype), exo.Cr.to(dtype))
    return plant, exo


class TrackingProblem(WindowSizes, nn.Module):
    """Plant + exosystem + windowed reconstruction + cost.

    The problem computes in one dtype: the plant's and the reference's, the wider of the two
    where they differ (a float32 plant with a float64 reference: float64), or a black-box plant's
    own; the reference, the weights and ``x0`` are converted to it. Every argument below gives
    ``batch`` episodes or one, shared.

    Parameters
    ----------
    plant : LinearPlant or BlackBoxPlant
        Batch of plants ``(batch, ...)``: ``A (batch, n, n)``, ``B (batch, n, m)``,
        ``C (batch, p, n)``, or a plant seen only through reset/step.
    exo : Exosystem
        Batch of exosystems with the same batch size (or one): ``F (batch, q, q)``,
        ``w0 (batch, q)``, ``Cr (batch, p, q)``.
    Q : float or torch.Tensor or array_like
        ``(batch, p, p)`` tracking-error weight; a scalar means that scalar times the identity,
        a ``(p, p)`` matrix is shared.
    R : float or torch.Tensor or array_like
        ``(batch, m, m)`` input weight; a scalar means that scalar times the identity.
    gamma : float or torch.Tensor or array_like
        ``(batch,)`` (or a scalar, shared) discount in (0, 1].
    window : int, optional
        N, the length of the input/output window; None: the plant's observability index
        (at least 2), as ``learner.window: null`` in a config. A plant without a model needs it.
    x0 : torch.Tensor or array_like, optional
        ``(batch, n)`` or ``(n,)`` initial plant state (zeros when omitted).
    batch : int, optional
        The number of episodes (default: the larger of the plant's and the reference's).
    check : bool
        Test the method's assumptions on a plant with a model (observability, a window
        at least the observability index, sqrt(gamma) F stable, stabilizability;
        :func:`~.assumptions.check_assumptions`): a one-line :class:`~torch_msql.errors.MsqlInputError`,
        the command line's. False only for a part of a problem that passed them.

    Attributes
    ----------
    step_hooks : list of StepHook
        The :data:`StepHook` s between the caller and the plant, innermost first, added and
        removed by :meth:`step_hook`; the one added last runs first (it sees the caller's
        ``u``) unless it asked to be innermost.

    Raises
    ------
    ValueError
        The plant's and the reference's batches differ (neither is one nor ``batch``), or a
        black-box plant's batch is not ``batch``.
    MsqlInputError
        With ``check``: a :class:`~torch_msql.errors.PlantError` (unobservable (A, C),
        sqrt(gamma) F not stable, not stabilizable) or a :class:`~torch_msql.errors.ConfigError`
        (a window shorter than the observability index); ``window=None`` for a plant without a
        model.
    """

    def __init__(self, plant: LinearPlant, exo: Exosystem, Q, R, gamma, window: int | None = None, x0=None,
                 batch: int | None = None, *, check: bool = True):
        super().__init__()
        plant, exo = _one_dtype(plant, exo)
        batch = batch or max(plant.batch, exo.batch)
        if not {plant.batch, exo.batch} <= {1, batch}:
            raise ValueError(f"plant batch {plant.batch} and reference batch {exo.batch} differ "
                             f"({batch} episodes)")
        if plant.batch != batch and is_black_box(plant):
            raise ValueError(f"plant batch {plant.batch} and {batch} episodes differ; a black-box plant "
                             "runs its own episodes")
        if plant.batch != batch:
            period = plant.sampling_period
            plant = LinearPlant(plant.A.expand(batch, -1, -1), plant.B.expand(batch, -1, -1),
                                plant.C.expand(batch, -1, -1))
            plant.sampling_period = period         # one plant's period: one float, shared
        if exo.batch != batch:
            exo = Exosystem(exo.F.expand(batch, -1, -1), exo.w0.expand(batch, -1),
                            exo.Cr.expand(batch, -1, -1))
        self.plant, self.exo = plant, exo
        dtype, device = (plant.dtype, plant.device) if is_black_box(plant) else (plant.A.dtype, plant.A.device)
        as_batch = lambda M: torch.as_tensor(M, dtype=dtype, device=device)  # noqa: E731
        self.register_buffer("Q", self._weight(as_batch(Q), plant.noutputs, batch))
        self.register_buffer("R", self._weight(as_batch(R), plant.ninputs, batch))
        self.register_buffer("gamma", as_batch(gamma).reshape(-1).expand(batch).clone())
        x0 = torch.zeros(batch, plant.nstates, dtype=dtype, device=device) if x0 is None else x0
        self.register_buffer("x0", as_batch(x0).expand(batch, plant.nstates).clone())
        if window is None:
            window = _default_window(plant)
        self.recon = WindowedReconstruction(window, plant.ninputs, plant.noutputs, exo.nstates)
        self.step_hooks: list[StepHook] = []
        if check and not is_black_box(plant):
            check_assumptions(self.plant, self.exo, self.gamma, window)

    @staticmethod
    def _weight(W: torch.Tensor, size: int, batch: int) -> torch.Tensor:
        """A scalar means that scalar times the identity; a matrix is shared or per episode."""
        return weight_matrix(W, size).expand(batch, size, size).clone()

    # -- sizes ---------------------------------------------------------------------------------
    @property
    def batch(self) -> int:
        """The number of episodes."""
        return self.plant.batch

    def reference_amplitude(self) -> torch.Tensor:
        """|w0|, the reference's size that scales the cost's initial windows.

        Under the servo formulation (no reference state) that of the reference it came from.

        Returns
        -------
        torch.Tensor
            ``(batch,)``.
        """
        exo = self.servo.exo if self.servo is not None else self.exo
        return exo.w0.norm(dim=-1).expand(self.batch)

    # -- simulation ----------------------------------------------------------------------------
    def initial_state(self) -> LoopState:
        """x0, w0 and an empty window.

        The window is valid only after N steps (see ``warm_up``). A black-box plant is reset:
        its x is the first measured y.

        Returns
        -------
        LoopState
            ``x (batch, n)``, ``w (batch, q)`` and an all-zero window ``ubar (batch, N, m)``,
            ``ybar (batch, N, p)``, ``wbar (batch, N, q)``.
        """
        dtype, device = self.x0.dtype, self.x0.device
        x0 = self.plant.start() if is_black_box(self.plant) else self.x0.clone()
        return LoopState(x0, self.exo.w0.clone(),
                         self.recon.empty(self.batch, dtype=dtype, device=device))

    def zp(self, state: LoopState) -> torch.Tensor:
        """The window vector ``zp = [ubar; ybar; w[k-N]]`` of ``state``.

        Parameters
        ----------
        state : LoopState
            The loop's state, its window ``(batch, *S, N, ...)``.

        Returns
        -------
        torch.Tensor
            ``(batch, *S, mN + pN + q)``.
        """
        return self.recon(state.window)

    def policy(self, K: torch.Tensor, state: LoopState) -> torch.Tensor:
        """The output-feedback policy ``u = -K zp``.

        Parameters
        ----------
        K : torch.Tensor
            ``(batch, m, nzp)``: the gains.
        state : LoopState
            The loop's state, its window ``(batch, *S, N, ...)``.

        Returns
        -------
        torch.Tensor
            ``u (batch, *S, m)``.
        """
        return -batched_matvec(K, self.zp(state))

    # Measurement noise and process disturbance of the learner's data (a .noise.Noise, set by
    # build_problem); only steps asked for with noisy=True see them, so evaluation is clean.
    noise = None
    # The global indices (batch,) of these episodes in their sweep when it is one shard or chunk
    # of a larger batch (set by torch_msql.run.episodes); None: 0 ... batch - 1. They key the draws.
    episodes = None
    # The servo formulation's parts (a torch_msql.system.servo.ServoParts) where this problem is the
    # error system of a tracking problem; its growth test's columns of z and signal size (batch,).
    servo = None
    growth_columns = None
    signal_scale = None

    def step(self, state: LoopState, u: torch.Tensor, noisy: bool = False):
        """Apply ``u`` for one step of the closed loop, through the :attr:`step_hooks`.

        Parameters
        ----------
        state : LoopState
            The loop's state at step k: ``x (batch, *S, n)``, ``w (batch, *S, q)``, its window.
        u : torch.Tensor
            ``(batch, *S, m)``: the input.
        noisy : bool
            Measure y with the measurement noise, and disturb the next state, when :attr:`noise`
            is set (the learner's data; evaluation stays clean).

        Returns
        -------
        next_state : LoopState
            The state at step k + 1 (its window holds the input the plant applied).
        U : torch.Tensor
            ``(batch, *S)``: the utility ``e'Qe + u'Ru`` of this step.
        e : torch.Tensor
            ``(batch, *S, p)``: the tracking error ``e = y - r`` of this step.
        """
        if not self.step_hooks:
            return self.plant_step(state, u, noisy)
        return self._through(len(self.step_hooks), state, u, noisy)

    def _through(self, depth: int, state: LoopState, u: torch.Tensor, noisy: bool):
        """The step as the hook ``depth - 1`` and those below it see it (0: the plant's own)."""
        if depth == 0:
            return self.plant_step(state, u, noisy)
        rest = lambda s, v, n=noisy: self._through(depth - 1, s, v, n)  # noqa: E731
        return self.step_hooks[depth - 1](state, u, noisy, rest)

    @contextlib.contextmanager
    def step_hook(self, hook: StepHook, innermost: bool = False):
        """``with problem.step_hook(hook):`` the step runs through ``hook`` meanwhile.

        Hooks may leave in any order.

        Parameters
        ----------
        hook : StepHook
            ``hook(state, u, noisy, step) -> (next state, U, e)``, where ``step(state, u, noisy)``
            runs the rest of the chain.
        innermost : bool
            Next to the plant, below the hooks there are (for a hook that stands for the plant,
            such as the load step, so that the others see its steps).

        Yields
        ------
        StepHook
            ``hook`` itself.
        """
        self.step_hooks.insert(0 if innermost else len(self.step_hooks), hook)
        try:
            yield hook
        finally:
            last = max(i for i, h in enumerate(self.step_hooks) if h is hook)
            del self.step_hooks[last]

    def plant_step(self, state: LoopState, u: torch.Tensor, noisy: bool = False):
        """:meth:`step` without the hooks: this problem's plant, cost and window update.

        The window and ``U`` hold the input the plant applied (a black-box plant may report one
        other than ``u``, :mod:`.protocol`); :func:`applied_input` reads it off the next state.

        Parameters
        ----------
        state : LoopState
            The loop's state at step k: ``x (batch, *S, n)``, ``w (batch, *S, q)``, its window.
        u : torch.Tensor
            ``(batch, *S, m)``: the input.
        noisy : bool
            As in :meth:`step`.

        Returns
        -------
        next_state : LoopState
            The state at step k + 1.
        U : torch.Tensor
            ``(batch, *S)``: the utility ``e'Qe + u'Ru``.
        e : torch.Tensor
            ``(batch, *S, p)``: the tracking error ``y - r``.
        """
        noisy = noisy and self.noise is not None
        y = self.plant.output(state.x)
        if noisy:
            y = self.noise.measure(y)
        e = y - self.exo.reference(state.w)
        if is_black_box(self.plant):
            # the input the plant received (saturated, ...) is what the cost and the window record
            x_next, u = self.plant.advance(state.x, u)
        else:
            x_next = self.plant(state.x, u)
        U = torch.einsum("bsi,bij,bsj->bs", *self._flat(e, self.Q)) \
            + torch.einsum("bsi,bij,bsj->bs", *self._flat(u, self.R))
        U = U.reshape(e.shape[:-1])
        window = self.recon.push(state.window, u, y, state.w)
        if noisy:
            x_next = self.noise.disturb(x_next)
        return LoopState(x_next, self.exo(state.w), window), U, e

    @staticmethod
    def _flat(v, W):
        flat = v.reshape(v.shape[0], -1, v.shape[-1])
        return flat, W, flat

    # -- ground truth --------------------------------------------------------------------------
    def ground_truth(self) -> GroundTruth:
        """H*, K* of this problem from its plant's model (:func:`~torch_msql.system.riccati.ground_truth`).

        Used only to measure a learner, never by it.

        Returns
        -------
        GroundTruth
            ``P (batch, n+q, n+q)``, ``H (batch, l, l)``, ``K (batch, m, nzp)``, ... with
            ``l = nzp + m``.

        Raises
        ------
        PlantError
            The plant is a black box (no model, hence no H*, K*).
        RiccatiError
            The discounted augmented ARE has no stabilizing solution for an episode.
        """
        if is_black_box(self.plant):
            raise PlantError("plant: a plant seen only through reset/step has no model, hence no H*, K*; "
                             "give validation: {kind: state_space, A, B, C} to compare with one")
        p, e = self.plant, self.exo
        return ground_truth(p.A, p.B, p.C, e.F, e.Cr, self.Q, self.R, self.gamma, self.window)


def _default_window(plant) -> int:
    """``window=None``: :func:`~.reconstruction.default_window` of a plant with a model."""
    if is_black_box(plant):
        raise MsqlInputError("window: a plant without a model needs the window given (at least its observability "
                             "index: the number of samples that determine its state)")
    return default_window(plant.A, plant.C)
