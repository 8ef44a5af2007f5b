"""Measurement noise on y and process disturbance on x, seeded, for the data a learner collects.

The plant the learner experiences is ``x[k+1] = A x[k] + B u[k] + d[k]``, ``y_meas[k] = C x[k] +
v[k]`` with ``d ~ process * N(0, I_n)`` and ``v ~ measurement * N(0, I_p)``, one standard
deviation per episode. Only the learner's data carry them (:mod:`.rollouts` asks for a noisy
step); the evaluation rollout and the ground truth are noise-free. The draws come from a CPU
generator of their own (never the probing generator), so they are identical on every device
and are saved and restored with a checkpoint.
"""

from __future__ import annotations

import torch

__all__ = ["Noise"]


class Noise:
    """``measurement (batch,)`` and ``process (batch,)`` standard deviations, ``seed``."""

    def __init__(self, measurement, process, batch: int, *, seed: int, dtype=torch.float64,
                 device=None):
        as_batch = lambda v: torch.as_tensor(v, dtype=dtype).reshape(-1).expand(batch).clone()  # noqa: E731
        self.measurement, self.process = as_batch(measurement), as_batch(process)
        self.dtype, self.device = dtype, device
        self.generator = torch.Generator().manual_seed(seed)

    @property
    def enabled(self) -> bool:
        return bool((self.measurement > 0).any() or (self.process > 0).any())

    def _draw(self, like: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        """``std (batch,)`` times N(0, 1) of the shape of ``like (batch, ...)``."""
        draw = torch.randn(like.shape, generator=self.generator, dtype=self.dtype)
        return (std.reshape(-1, *([1] * (like.dim() - 1))) * draw).to(like.device, like.dtype)

    def measure(self, y: torch.Tensor) -> torch.Tensor:
        """``y (batch, *S, p)`` as measured (unchanged, and no draw, when the level is zero)."""
        return y + self._draw(y, self.measurement) if bool((self.measurement > 0).any()) else y

    def disturb(self, x_next: torch.Tensor) -> torch.Tensor:
        """``x_next (batch, *S, n)`` plus the process disturbance of this step."""
        return x_next + self._draw(x_next, self.process) if bool((self.process > 0).any()) else x_next

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])
