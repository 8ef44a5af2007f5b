"""Plants the learner cannot see into: the batched ``reset`` / ``step`` protocol and its adapter.

A plant is anything with ``batch``, ``ninputs``, ``noutputs`` (and ``dtype``, ``device``) and

    reset() -> y (batch, p)          the first measured output of each episode
    step(u (batch, m)) -> y (batch, p), or (y (batch, p), u_applied (batch, m))
                                     apply u, return the next measured output and, optionally,
                                     the input the plant actually received (saturated, rate-
                                     limited, quantized); plain y means it received u
    save() -> s, restore(s)          optional: the plant's whole state, so that rows of the
                                     window_start schedule can branch off the behaviour

A plant that is linear in the input it actually received is learned exactly when that input is
what the data record: the window's ubar, the rows' u[k] and the utility u'Ru (the cost of what
the plant paid for) all use ``u_applied``; recording the command instead is windup (a clipped
command is not the input that moved the state). The reference stays on the learner's side; the
plant only maps u to y. :class:`LinearPlant` satisfies it too. :class:`BlackBoxPlant` lets
:class:`TrackingProblem` drive such a plant: the loop's ``x`` is the last measured
``y (batch, p)`` (``output(x) = x``) and ``forward`` calls ``step``, so the plant runs one
trajectory per episode and nothing can be simulated in parallel rows (``x`` with extra
dimensions is refused).
"""

from __future__ import annotations

import importlib
import os
import sys
from typing import Any, Protocol, runtime_checkable

import torch
from torch import nn

from ..errors import ConfigError, MsqlInputError, PlantError
from .plant import LinearPlant

__all__ = ["Plant", "BlackBoxPlant", "LinearSimulator", "is_black_box", "can_branch", "load_target",
           "call_factory", "build_python_plant", "model_problem"]


@runtime_checkable
class Plant(Protocol):
    """The batched plant protocol (see the module docstring); ``save``/``restore`` are optional.

    A plant is anything with these attributes and methods (and ``dtype``, ``device``); wrap it
    in :class:`BlackBoxPlant` to drive it from a :class:`~torch_msql.system.problem.TrackingProblem`.
    ``save() -> s`` and ``restore(s)``, where offered, copy the plant's whole state, so that rows
    of the window_start schedule can branch off the behaviour.

    Attributes
    ----------
    batch : int
        The number of episodes (trajectories run side by side).
    ninputs : int
        m, the input dimension.
    noutputs : int
        p, the output dimension.
    """

    batch: int
    ninputs: int
    noutputs: int

    def reset(self) -> torch.Tensor:
        """Start a fresh episode in every batch element.

        Returns
        -------
        torch.Tensor
            ``y (batch, p)``: the first measured output of each episode.
        """
        ...

    def step(self, u: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Apply ``u`` and return the next measured output.

        Parameters
        ----------
        u : torch.Tensor
            ``(batch, m)``: the input of each episode.

        Returns
        -------
        torch.Tensor or tuple of torch.Tensor
            ``y (batch, p)``, or ``(y (batch, p), u_applied (batch, m))`` with the input the
            plant actually received (saturated, rate-limited, quantized); plain y means it
            received ``u``.
        """
        ...


def can_branch(plant: Any) -> bool:
    """Whether ``plant`` offers ``save()`` and ``restore(s)``."""
    return callable(getattr(plant, "save", None)) and callable(getattr(plant, "restore", None))


def is_black_box(plant: Any) -> bool:
    """A plant seen only through reset/step (an adapter), not through matrices."""
    return isinstance(plant, BlackBoxPlant)


class BlackBoxPlant(nn.Module):
    """The :class:`LinearPlant` interface (``output``, ``forward``, sizes) over a protocol plant.

    Every output's shape is checked: ``(batch, p)``, and an applied input's ``(batch, m)``, else
    :class:`PlantError`. A non-finite output is passed on: the learner's monitor flags that
    episode (diverged) and freezes it, as it does for the project's own simulator. The loop's
    ``x`` is the last measured ``y (batch, p)``.

    Parameters
    ----------
    plant : Plant
        An object with the protocol (``batch``, ``ninputs``, ``noutputs``, ``reset()``,
        ``step(u)``; optionally ``save()``, ``restore(s)``).
    dtype : torch.dtype
        Of the learner's tensors (the plant's outputs are converted to it; default float64).
    device : torch.device or str, optional
        Of the learner's tensors (default the CPU).
    name : str
        The config key the plant came from, for messages (``plant``).
    """

    def __init__(self, plant: Any, dtype: torch.dtype = torch.float64, device=None, name: str = "plant"):
        super().__init__()
        self.inner, self.name = plant, name
        self.dtype, self.device = dtype, torch.device(device or "cpu")
        self._batch, self._m, self._p = (int(getattr(plant, a)) for a in ("batch", "ninputs", "noutputs"))
        self.steps = 0

    @property
    def batch(self) -> int:
        """The number of episodes."""
        return self._batch

    @property
    def ninputs(self) -> int:
        """m, the input dimension."""
        return self._m

    @property
    def noutputs(self) -> int:
        """p, the output dimension."""
        return self._p

    @property
    def nstates(self) -> int:
        """The loop's ``x`` is the last measured y: p."""
        return self._p

    def _measured(self, y, what: str) -> torch.Tensor:
        y = torch.as_tensor(y, dtype=self.dtype, device=self.device)
        if tuple(y.shape) != (self._batch, self._p):
            raise PlantError(f"{self.name}: {what} returned shape {tuple(y.shape)}; expected (batch, p) = "
                             f"({self._batch}, {self._p})")
        return y

    def reset(self) -> torch.Tensor:
        """Reset the plant: a fresh episode.

        Returns
        -------
        torch.Tensor
            ``y (batch, p)``: the first measured output.

        Raises
        ------
        PlantError
            The plant returned another shape than ``(batch, p)``.
        """
        self.steps = 0
        return self._measured(self.inner.reset(), "reset()")

    def step(self, u: torch.Tensor) -> torch.Tensor:
        """Apply ``u``; the next measured output.

        Parameters
        ----------
        u : torch.Tensor
            ``(batch, m)``.

        Returns
        -------
        torch.Tensor
            ``y (batch, p)``.

        Raises
        ------
        ValueError
            ``u`` is not ``(batch, m)``.
        PlantError
            The plant returned a wrong shape.
        """
        return self.step_applied(u)[0]

    def step_applied(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Apply ``u``; the next measured output and the input the plant received.

        Parameters
        ----------
        u : torch.Tensor
            ``(batch, m)``.

        Returns
        -------
        y : torch.Tensor
            ``(batch, p)``: the next measured output.
        u_applied : torch.Tensor
            ``(batch, m)``: the input the plant reports having received, or ``u`` itself when it
            reports none.

        Raises
        ------
        ValueError
            ``u`` is not ``(batch, m)`` (a black-box plant steps one trajectory per episode).
        PlantError
            The plant returned a tuple of other than two, or a wrong shape of y or u_applied.
        """
        if tuple(u.shape) != (self._batch, self._m):
            raise ValueError(f"{self.name}: a black-box plant steps one trajectory per episode: u must be "
                             f"({self._batch}, {self._m}), got {tuple(u.shape)}")
        out = self.inner.step(u.detach())
        applied = u
        if isinstance(out, tuple):
            if len(out) != 2:
                raise PlantError(f"{self.name}: step() returned a tuple of {len(out)}; expected y or "
                                 "(y, u_applied)")
            out, applied = out
            applied = torch.as_tensor(applied, dtype=self.dtype, device=self.device)
            if tuple(applied.shape) != (self._batch, self._m):
                raise PlantError(f"{self.name}: step() returned an applied input of shape "
                                 f"{tuple(applied.shape)}; expected (batch, m) = ({self._batch}, {self._m})")
        y = self._measured(out, "step()")
        self.steps += 1
        return y, applied

    def save(self):
        """The wrapped plant's ``save()``: its whole state.

        Returns
        -------
        object
            Whatever the plant's ``save()`` returns, for :meth:`restore`.
        """
        return self.inner.save()

    def restore(self, s) -> None:
        """The wrapped plant's ``restore(s)``.

        Parameters
        ----------
        s : object
            What :meth:`save` returned.
        """
        self.inner.restore(s)

    @property
    def branchable(self) -> bool:
        """Whether the wrapped plant offers ``save()`` and ``restore(s)``."""
        return can_branch(self.inner)

    # -- the LinearPlant interface used by TrackingProblem ----------------------------------------
    def start(self) -> torch.Tensor:
        """The loop's initial ``x``: the output of :meth:`reset`.

        Returns
        -------
        torch.Tensor
            ``(batch, p)``.
        """
        return self.reset()

    def output(self, x: torch.Tensor) -> torch.Tensor:
        """The measured y is the loop's x.

        Parameters
        ----------
        x : torch.Tensor
            ``(batch, p)``: the loop's state, the last measured output.

        Returns
        -------
        torch.Tensor
            ``x`` itself, ``y (batch, p)``.
        """
        return x

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The next measured output; ``x`` (the last one) is the plant's own business.

        Parameters
        ----------
        x : torch.Tensor
            ``(batch, p)``: the last measured output (unused).
        u : torch.Tensor
            ``(batch, m)``: the input.

        Returns
        -------
        torch.Tensor
            ``x_next = y (batch, p)``.
        """
        return self.step(u)

    def advance(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward` and the input actually applied.

        Parameters
        ----------
        x : torch.Tensor
            ``(batch, p)``: the last measured output (unused).
        u : torch.Tensor
            ``(batch, m)``: the input.

        Returns
        -------
        x_next : torch.Tensor
            ``(batch, p)``: the next measured output.
        u_applied : torch.Tensor
            ``(batch, m)``: the input the plant received.
        """
        return self.step_applied(u)


class LinearSimulator:
    """:class:`LinearPlant` as a protocol plant: it keeps the state ``x (batch, n)`` itself.

    ``save``/``restore`` copy ``x``, so every schedule works on it.

    Parameters
    ----------
    plant : LinearPlant
        ``A (batch, n, n)``, ``B (batch, n, m)``, ``C (batch, p, n)``.
    x0 : torch.Tensor or array_like, optional
        ``(batch, n)`` or ``(n,)``: the state :meth:`reset` returns to (zeros if omitted).
    """

    def __init__(self, plant: LinearPlant, x0: torch.Tensor | None = None):
        self.plant = plant
        self.dtype, self.device = plant.A.dtype, plant.A.device
        x0 = torch.zeros(plant.nstates, dtype=self.dtype, device=self.device) if x0 is None else x0
        self.x0 = torch.as_tensor(x0, dtype=self.dtype, device=self.device).expand(plant.batch, plant.nstates).clone()
        self.x = self.x0.clone()
        self.batch, self.ninputs, self.noutputs = plant.batch, plant.ninputs, plant.noutputs

    def reset(self) -> torch.Tensor:
        """``x`` back to ``x0``; its output.

        Returns
        -------
        torch.Tensor
            ``y (batch, p)``.
        """
        self.x = self.x0.clone()
        return self.plant.output(self.x)

    def step(self, u: torch.Tensor) -> torch.Tensor:
        """One step of the plant from its state ``x``.

        Parameters
        ----------
        u : torch.Tensor
            ``(batch, m)``.

        Returns
        -------
        torch.Tensor
            ``y (batch, p)`` of the next state.
        """
        self.x = self.plant(self.x, u)
        return self.plant.output(self.x)

    def save(self) -> torch.Tensor:
        """A copy of the state.

        Returns
        -------
        torch.Tensor
            ``x (batch, n)``.
        """
        return self.x.clone()

    def restore(self, s: torch.Tensor) -> None:
        """Set the state to a copy of ``s``.

        Parameters
        ----------
        s : torch.Tensor
            ``x (batch, n)``, as :meth:`save` returned it.
        """
        self.x = s.clone()


def load_target(spec: str, key: str):
    """The object named by ``"package.module:attribute"`` (``key``: the config key, for messages),
    imported with the current folder on ``sys.path`` (as ``python -m`` has it)."""
    module, sep, attr = spec.partition(":")
    if not sep or not module or not attr:
        raise ConfigError(f"{key}: expected 'module:name' (for example mypkg.plants:make), got {spec!r}")
    # the current folder first, as `python -m` has it: the console script's sys.path[0] is its bin folder
    if os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    try:
        mod = importlib.import_module(module)
    except Exception as exc:          # ImportError, or the module's own failure while importing
        raise ConfigError(f"{key}: cannot import module {module!r} ({type(exc).__name__}: {exc}; searched "
                          f"the current folder {os.getcwd()!r}, PYTHONPATH and the installed packages)"
                          .replace("\n", " ")) from None
    obj = mod
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ConfigError(f"{key}: module {module!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise ConfigError(f"{key}: {spec!r} is not callable")
    return obj


def call_factory(factory, kwargs: dict, key: str):
    """``factory(**kwargs)``; its failure is the user's plant refusing its arguments."""
    try:
        return factory(**kwargs)
    except MsqlInputError:
        raise
    except Exception as exc:
        raise PlantError(f"{key}: building the plant failed: {type(exc).__name__}: {exc}".replace("\n", " ")) from None


def build_python_plant(target: str, kwargs: dict, key: str = "plant.target") -> Any:
    """``plant: {kind: python, target: "module:factory", kwargs}``: the factory's object."""
    plant = call_factory(load_target(target, key), dict(kwargs or {}), key)
    missing = [a for a in ("batch", "ninputs", "noutputs", "reset", "step") if not hasattr(plant, a)]
    if missing:
        raise PlantError(f"{key}: {target!r} returned a {type(plant).__name__} without {', '.join(missing)}; "
                         "a plant needs batch, ninputs, noutputs, reset() and step(u) (torch_msql.system."
                         "protocol.Plant)")
    return plant


def model_problem(problem):
    """The tracking problem with a model, for the truth and the model-side checks: ``problem``
    itself when its plant is a :class:`LinearPlant`, else its ``validation`` problem (set by
    the config's ``validation:``), or None when there is no model."""
    return getattr(problem, "validation", None) if is_black_box(problem.plant) else problem
