"""Plants that fail the way users' plants do, for the failed-run tests: a NaN from step(), and a
Gymnasium env that ends its episode. Their model (validation) is x[k+1] = 0.5 x + u, y = x."""

from __future__ import annotations

import numpy as np
import torch

A, B, C = 0.5, 1.0, 1.0


class NaNPlant:
    """x[k+1] = A x + B u, y = C x; episode ``episode``'s y is NaN from step ``at`` on."""

    def __init__(self, batch: int = 1, at: int = 40, episode: int = 0):
        self.batch, self.ninputs, self.noutputs = batch, 1, 1
        self.at, self.episode, self.k = at, episode, 0
        self.x = torch.zeros(batch, 1, dtype=torch.float64)

    def reset(self):
        self.x = torch.zeros_like(self.x)
        return C * self.x

    def step(self, u):
        self.k += 1
        self.x = A * self.x + B * u
        y = C * self.x
        if self.k >= self.at:
            y[self.episode] = float("nan")
        return y


def nan_plant(**kwargs) -> NaNPlant:
    return NaNPlant(**kwargs)


def ending_env(steps: int = 50):
    """A Gymnasium env of the same plant that terminates after ``steps`` steps."""
    import gymnasium as gym

    class Ending(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)
        action_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.x, self.k = np.zeros(1), 0
            return C * self.x, {}

        def step(self, action):
            self.x, self.k = A * self.x + B * np.asarray(action, dtype=np.float64), self.k + 1
            return C * self.x, 0.0, self.k >= steps, False, {}

    return Ending()


class TwoOutputs:
    """Two decoupled copies of the plant: p = 2 outputs, for a reference of the wrong size."""

    batch, ninputs, noutputs = 1, 2, 2

    def reset(self):
        self.x = torch.zeros(1, 2, dtype=torch.float64)
        return C * self.x

    def step(self, u):
        self.x = A * self.x + B * u
        return C * self.x


def two_outputs() -> TwoOutputs:
    return TwoOutputs()
