"""Plants of their own for the plant-protocol tests: their matrices are hidden inside them, drawn
from a seed by :func:`matrices`, which the tests call again for the truth (``validation``)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch


def matrices(seed: int, n: int = 2, m: int = 1, p: int = 1, radius: float = 0.8):
    """``A (n, n)`` of spectral radius ``radius``, ``B (n, m)``, ``C (p, n)`` as float64 arrays."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A *= radius / np.abs(np.linalg.eigvals(A)).max()
    return A, rng.standard_normal((n, m)), rng.standard_normal((p, n))


class HiddenLinearEnv(gym.Env):
    """x[k+1] = A x[k] + B u[k], observation y = C x; reward 0, never terminates."""

    def __init__(self, seed: int = 0):
        self._A, self._B, self._C = matrices(seed)
        n, m = self._B.shape
        p = self._C.shape[0]
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (p,), np.float64)
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (m,), np.float64)
        self._x = np.zeros(n)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._x = np.zeros_like(self._x)
        return self._C @ self._x, {}

    def step(self, action):
        self._x = self._A @ self._x + self._B @ np.asarray(action, dtype=np.float64)
        return self._C @ self._x, 0.0, False, False, {}


class HiddenBatch:
    """A batched torch plant of ``len(seeds)`` hidden linear systems, with save/restore when
    ``branchable``; ``bad_shape``: step() returns the wrong shape (for the refusal test); ``u_max``:
    the actuator saturates at +-u_max and step() reports the input applied, ``(y, u_applied)``."""

    def __init__(self, seeds=(0,), branchable: bool = True, bad_shape: bool = False, u_max: float | None = None):
        A, B, C = (torch.tensor(np.stack(M), dtype=torch.float64) for M in zip(*(matrices(s) for s in seeds)))
        self._A, self._B, self._C = A, B, C
        self.batch, self.ninputs, self.noutputs = len(seeds), B.shape[-1], C.shape[-2]
        self._x = torch.zeros(self.batch, A.shape[-1], dtype=torch.float64)
        self._bad, self._u_max = bad_shape, u_max
        if not branchable:
            self.save = self.restore = None

    def reset(self):
        self._x = torch.zeros_like(self._x)
        return torch.einsum("bpn,bn->bp", self._C, self._x)

    def step(self, u):
        if self._u_max is not None:
            u = u.clamp(-self._u_max, self._u_max)
        self._x = torch.einsum("bij,bj->bi", self._A, self._x) + torch.einsum("bij,bj->bi", self._B, u)
        y = torch.einsum("bpn,bn->bp", self._C, self._x)
        y = y[:, :0] if self._bad else y
        return y if self._u_max is None else (y, u)

    def save(self):
        return self._x.clone()

    def restore(self, s):
        self._x = s.clone()


def make_batch(**kwargs) -> HiddenBatch:
    return HiddenBatch(**kwargs)


def broken_factory(**kwargs):
    raise RuntimeError("the simulator license expired")


def make_vector(seeds=(0,)):
    """The envs of ``seeds`` as one Gymnasium VectorEnv (the factory form of plant.env)."""
    return gym.vector.SyncVectorEnv([lambda s=s: HiddenLinearEnv(seed=s) for s in seeds])
