"""Measurement noise on y and process disturbance on x, seeded, for the data a learner collects.

The plant the learner experiences is ``x[k+1] = A x[k] + B u[k] + d[k]``, ``y_meas[k] = C x[k] +
v[k]`` with ``d ~ process * N(0, I_n)`` and ``v ~ measurement * N(0, I_p)``, one standard
deviation per episode. Only the learner's data carry them (:mod:`.rollouts` asks for a noisy
step); the evaluation rollout and the ground truth are noise-free. The draws are keyed per
episode (:mod:`.draws`, streams of their own, never the probing's): the c-th noisy step's draws
of episode i depend only on (seed, i, c), so they are identical on every device and in every
batch or shard that holds episode i (the learners take the same steps in every episode); a
checkpoint saves the two step counters.
"""

from __future__ import annotations

import torch

from .draws import STREAMS, keyed_normal

__all__ = ["Noise"]


class Noise:
    """``measurement (batch,)`` and ``process (batch,)`` standard deviations, ``seed``;
    ``episodes (batch,)``: the global episode indices that key the draws (default 0 ... batch - 1)."""

    def __init__(self, measurement, process, batch: int, *, seed: int, dtype=torch.float64,
                 device=None, episodes: torch.Tensor | None = None):
        as_batch = lambda v: torch.as_tensor(v, dtype=dtype).reshape(-1).expand(batch).clone()  # noqa: E731
        self.measurement, self.process = as_batch(measurement), as_batch(process)
        self.dtype, self.device, self.seed = dtype, device, seed
        self.episodes = torch.arange(batch) if episodes is None else torch.as_tensor(episodes).reshape(-1).cpu()
        self.steps = {"measurement": 0, "process": 0}      # noisy steps so far, per kind

    def select(self, start: int, stop: int) -> "Noise":
        """The noise of episodes ``start ... stop - 1`` of this batch (the same draws)."""
        part = Noise(self.measurement[start:stop], self.process[start:stop], stop - start, seed=self.seed,
                     dtype=self.dtype, device=self.device, episodes=self.episodes[start:stop])
        part.steps = dict(self.steps)
        return part

    def subset(self, idx: torch.Tensor) -> "Noise":
        """Episodes ``idx (k,)`` of this batch, drawing for themselves alone (the same draws) on
        this noise's own step counters, shared: the whole batch's count goes on while it is used."""
        idx = idx.cpu()
        part = Noise(self.measurement[idx], self.process[idx], len(idx), seed=self.seed, dtype=self.dtype,
                     device=self.device, episodes=self.episodes[idx])
        part.steps = self.steps
        return part

    @property
    def enabled(self) -> bool:
        return bool((self.measurement > 0).any() or (self.process > 0).any())

    def _add(self, like: torch.Tensor, kind: str) -> torch.Tensor:
        """``like (batch, ...)`` plus ``std (batch,)`` times N(0, 1) of its shape, keyed by this
        kind's step counter (which counts every call, drawn or not, so that a batch whose levels
        are all zero keeps the same count as one that draws)."""
        std, step = getattr(self, kind), self.steps[kind]
        self.steps[kind] = step + 1
        if not bool((std > 0).any()):
            return like
        draw = keyed_normal(self.seed, STREAMS[kind], self.episodes, step, tuple(like.shape[1:]), self.dtype)
        return like + (std.reshape(-1, *([1] * (like.dim() - 1))) * draw).to(like.device, like.dtype)

    def measure(self, y: torch.Tensor) -> torch.Tensor:
        """``y (batch, *S, p)`` as measured (unchanged, and no draw, when the level is zero)."""
        return self._add(y, "measurement")

    def disturb(self, x_next: torch.Tensor) -> torch.Tensor:
        """``x_next (batch, *S, n)`` plus the process disturbance of this step."""
        return self._add(x_next, "process")

    def state_dict(self) -> dict:
        return {"steps": dict(self.steps)}

    def load_state_dict(self, state: dict) -> None:
        self.steps = {kind: int(count) for kind, count in state["steps"].items()}
