"""Gymnasium environments as protocol plants (:mod:`.protocol`): observation y, action u.

The reward is ignored (the utility comes from the config's ``cost``); ``terminated`` or
``truncated`` end the one trajectory the learner needs, so they are an error, not a reset. An
action outside a bounded Box is clipped to it here, before the env sees it, and the clipped
action is reported as the input applied (:mod:`.protocol`): an actuator's limits are the
action space's bounds, and the data then record what the plant received.
``gymnasium`` is an optional extra, imported only here and only when such a plant is built.
"""

from __future__ import annotations

import importlib

import numpy as np
import torch

from ..errors import ConfigError, PlantError
from .protocol import call_factory, load_target

__all__ = ["GymPlant", "build_gym_plant", "require_gymnasium"]


def require_gymnasium():
    """The ``gymnasium`` module, or one line saying what to install."""
    try:
        return importlib.import_module("gymnasium")
    except ImportError:
        raise ConfigError('plant.kind: gymnasium needs the optional extra: pip install -e ".[gym]"') from None


def _space_size(space, what: str, key: str) -> int:
    shape = getattr(space, "shape", None)
    if shape is None or len(shape) != 1:
        raise PlantError(f"{key}: the env's {what} space must be a flat Box (one vector), got {space}")
    return int(shape[0])


def _bound(space, name: str, default: float, size: int) -> np.ndarray:
    """The action space's ``low`` or ``high`` as ``(size,)`` float64 (``default`` for a space without)."""
    return np.broadcast_to(np.asarray(getattr(space, name, default), dtype=np.float64), (size,))


class GymPlant:
    """``batch`` Gymnasium envs stepped together (or one ``VectorEnv`` of ``num_envs``).

    Args:
        envs: a list of ``gymnasium.Env`` (one episode each) or a single ``VectorEnv``.
        seed: ``reset(seed=...)`` of the first reset (env i of a list gets ``seed + i``); later
            resets continue the envs' own random streams.
        dtype, device: of the returned outputs.
    """

    def __init__(self, envs, seed: int | None = 0, dtype=torch.float64, device=None, key: str = "plant.env"):
        gym = require_gymnasium()
        self.vector = isinstance(envs, gym.vector.VectorEnv)
        self.envs, self.seed, self.key = envs, seed, key
        self.dtype, self.device = dtype, device
        if self.vector:
            self.batch = int(envs.num_envs)
            obs, act = envs.single_observation_space, envs.single_action_space
            spaces = [act] * self.batch
        else:
            self.batch = len(envs)
            obs, act = envs[0].observation_space, envs[0].action_space
            spaces = [env.action_space for env in envs]
        self.noutputs = _space_size(obs, "observation", key)
        self.ninputs = _space_size(act, "action", key)
        # each env's own bounds (batch, m): the envs of a list may limit their actuators differently
        self.low = np.stack([_bound(s, "low", -np.inf, self.ninputs) for s in spaces])
        self.high = np.stack([_bound(s, "high", np.inf, self.ninputs) for s in spaces])
        self._seeded = False

    def _tensor(self, obs) -> torch.Tensor:
        return torch.as_tensor(np.asarray(obs, dtype=np.float64), dtype=self.dtype, device=self.device)

    def reset(self) -> torch.Tensor:
        seed, self._seeded = (None if self._seeded else self.seed), True
        if self.vector:
            obs, _ = self.envs.reset(seed=seed)
            return self._tensor(obs)
        seeds = [None if seed is None else seed + i for i in range(self.batch)]
        return self._tensor(np.stack([np.asarray(env.reset(seed=s)[0], dtype=np.float64).reshape(-1)
                                      for env, s in zip(self.envs, seeds)]))

    def step(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``u (batch, m)`` -> ``(y (batch, p), u_applied (batch, m))``: u clipped to the action space."""
        actions = np.clip(u.detach().cpu().numpy().astype(np.float64), self.low, self.high)
        applied = self._tensor(actions)
        if self.vector:
            obs, _, terminated, truncated, _ = self.envs.step(actions)
            self._check_done(np.asarray(terminated) | np.asarray(truncated))
            return self._tensor(obs), applied
        out, done = [], []
        for env, a in zip(self.envs, actions):
            obs, _, terminated, truncated, _ = env.step(a)
            out.append(np.asarray(obs, dtype=np.float64).reshape(-1))
            done.append(bool(terminated or truncated))
        self._check_done(np.array(done))
        return self._tensor(np.stack(out)), applied

    def _check_done(self, done: np.ndarray) -> None:
        if done.any():
            b = int(np.flatnonzero(done)[0])
            raise PlantError(f"{self.key}: env {b} ended its episode (terminated or truncated); the learner "
                             "needs one unbroken trajectory: raise the env's time limit (for a registered "
                             "id, plant.kwargs.max_episode_steps) or make it not terminate")


def build_gym_plant(env: str, kwargs: dict | list, num_envs: int | None, seed: int, dtype, device) -> GymPlant:
    """``plant: {kind: gymnasium, env, kwargs, num_envs}``: ``env`` is ``"module:Class"`` (or a
    factory, which may return a ``VectorEnv``) or a registered id; ``kwargs`` one mapping for
    all envs or a list of them, one per env."""
    gym = require_gymnasium()
    per_env = kwargs if isinstance(kwargs, list) else None
    if per_env is not None and num_envs not in (None, len(per_env)):
        raise ConfigError(f"plant.num_envs: {num_envs} but plant.kwargs lists {len(per_env)} mappings; "
                          "give one mapping per env or a single mapping")
    count = len(per_env) if per_env is not None else (num_envs or 1)
    if ":" in env:
        factory = load_target(env, "plant.env")
    else:
        if env not in gym.registry:
            raise ConfigError(f"plant.env: {env!r} is neither 'module:Class' nor a registered Gymnasium id")
        factory = lambda **kw: gym.make(env, **kw)  # noqa: E731
    envs = [call_factory(factory, per_env[i] if per_env is not None else dict(kwargs or {}), "plant.env")
            for i in range(count)]
    if isinstance(envs[0], gym.vector.VectorEnv):
        if count != 1:
            raise ConfigError("plant.num_envs: the env is a VectorEnv already (its num_envs gives the "
                              "episodes); leave plant.num_envs out")
        return GymPlant(envs[0], seed, dtype, device)
    if not all(isinstance(e, gym.Env) for e in envs):
        raise ConfigError(f"plant.env: {env!r} did not give a gymnasium.Env (got {type(envs[0]).__name__})")
    return GymPlant(envs, seed, dtype, device)
