"""Probing (exploration) signals added to the policy's action while learning.

Each signal maps the global step index k to an ``(batch, m)`` tensor. The ``gaussian`` draws are
keyed per episode (:mod:`torch_msql.system.draws`): episode i's probing at step k depends only on
(seed, i, k), so a sweep gives the same numbers in any batch or shard that holds episode i.
"""

from __future__ import annotations

import torch

from ..system.draws import STREAMS, keyed_normal

__all__ = ["PROBING_SIGNALS", "Probing", "reference_size", "relative_scale"]

PROBING_SIGNALS = ("paper", "gaussian", "none")


def reference_size(exo) -> torch.Tensor:
    """``(batch,)``: ``||Cr||_2 ||w0||``, the size of the reference an episode tracks (its
    amplitude, for a sinusoid with ``Cr = [1, 0]``)."""
    return torch.linalg.matrix_norm(exo.Cr, ord=2) * exo.w0.norm(dim=-1)


def relative_scale(scale: float, exo) -> torch.Tensor:
    """``(batch,)``: ``scale`` times each episode's reference size, so that the probing keeps the
    same ratio to the signals it excites at 1 V and at 311 V (the ratio, not the absolute size,
    sets the attainable accuracy: SPEC section 6). Where the reference is zero the scale stays
    absolute (input units)."""
    size = reference_size(exo)
    return scale * torch.where(size > 0, size, torch.ones_like(size))


class Probing:
    """A probing (exploration) signal added to the policy's action while learning.

    Calling it with the global step index k gives the probing ``(batch, m)`` of that step
    (:meth:`grid`: many steps at once). The ``gaussian`` draws are keyed per episode: episode i's
    probing at step k depends only on (seed, i, k).

    Parameters
    ----------
    signal : str
        ``paper`` (eq. 47: ``7 sin k + 5 cos 2k + 9 sin 8k + 2 cos 6k``, times ``scale``; the
        paper's own scale is 0.001), ``gaussian`` (``scale`` times N(0, 1), seeded), or ``none``.
        Input channel c > 0 of ``paper`` runs at time ``k (1 + 0.37 c)`` so that channels are not
        copies of each other (the paper's plant has one input).
    scale : float or torch.Tensor or array_like
        A number, ``(batch,)`` one per episode (:func:`relative_scale` makes it a fraction of each
        episode's reference size), or ``(batch, m)`` one per episode and input (the inputs'
        natural sizes, ``learner.exploration.input_scale``).
    batch : int
        The number of episodes.
    ninputs : int
        m, the plant's input dimension.
    seed : int
        Seeds the ``gaussian`` draws.
    dtype : torch.dtype
        Of the probing (default float64; a learner needs its problem's dtype).
    device : torch.device or str, optional
        Of the probing (the draws are made on the CPU, so identical on every device).
    episodes : torch.Tensor, optional
        ``(batch,)``: the global indices of the episodes (default 0 ... batch - 1), which key the
        draws.

    Raises
    ------
    ValueError
        ``signal`` is not one of ``paper``, ``gaussian``, ``none``.
    """

    def __init__(self, signal: str, scale, batch: int, ninputs: int, *, seed: int,
                 dtype=torch.float64, device=None, episodes: torch.Tensor | None = None):
        if signal not in PROBING_SIGNALS:
            raise ValueError(f"unknown probing signal {signal!r}; choose one of {PROBING_SIGNALS}")
        self.signal = signal
        # (batch, 1) or (batch, m), on the CPU beside the generator; the draws are scaled before moving
        scale = torch.as_tensor(scale, dtype=dtype)
        per_input = scale.dim() == 2 and scale.shape[-1] == ninputs and ninputs > 1
        self.scale = (scale.reshape(-1, ninputs) if per_input else scale.reshape(-1, 1)).expand(batch, -1).cpu()
        self.batch, self.ninputs, self.dtype, self.device = batch, ninputs, dtype, device
        # drawn on the CPU, so identical on every device; nothing to carry but (seed, episodes)
        self.seed = seed
        self.episodes = torch.arange(batch) if episodes is None else torch.as_tensor(episodes).reshape(-1).cpu()

    def __call__(self, k: int) -> torch.Tensor:
        """Probing at step ``k``: ``(batch, m)``."""
        return self.grid(torch.tensor(k))

    def grid(self, steps: torch.Tensor) -> torch.Tensor:
        """Probing at the steps ``steps`` at once: the numbers :meth:`__call__` gives at each.

        Parameters
        ----------
        steps : torch.Tensor
            Global step indices (int64), any shape ``S``.

        Returns
        -------
        torch.Tensor
            ``(batch, *S, m)``.
        """
        steps = torch.as_tensor(steps, dtype=torch.int64).cpu()
        shape = (self.batch, *steps.shape, self.ninputs)
        if self.signal == "none" or not bool(self.scale.any()):
            return torch.zeros(shape, dtype=self.dtype, device=self.device)
        scale = self.scale.reshape(self.batch, *([1] * steps.dim()), -1)
        if self.signal == "gaussian":
            draw = keyed_normal(self.seed, STREAMS["probing"], self.episodes, steps, (self.ninputs,), self.dtype)
            return (scale * draw).to(self.device)
        t = steps.to(self.dtype).unsqueeze(-1) * (1.0 + 0.37 * torch.arange(self.ninputs, dtype=self.dtype))
        value = 7 * torch.sin(t) + 5 * torch.cos(2 * t) + 9 * torch.sin(8 * t) + 2 * torch.cos(6 * t)
        return (scale * value).to(self.device)

    def select(self, idx: torch.Tensor) -> "Probing":
        """The probing of some episodes of this batch, made for those episodes alone.

        Parameters
        ----------
        idx : torch.Tensor
            ``(k,)``: indices of episodes in this batch.

        Returns
        -------
        Probing
            Of batch k, with the same draws (keyed by their global indices).
        """
        idx = idx.cpu()
        return Probing(self.signal, self.scale[idx], len(idx), self.ninputs, seed=self.seed, dtype=self.dtype,
                       device=self.device, episodes=self.episodes[idx])

    def state_dict(self) -> dict:
        """The draws are a function of (seed, episode, k): the learner's k is the whole state.

        Returns
        -------
        dict
            ``{"seed": seed}``.
        """
        return {"seed": self.seed}

    def load_state_dict(self, state: dict) -> None:
        """Check a checkpoint's probing against this one (there is nothing else to restore).

        Parameters
        ----------
        state : dict
            What :meth:`state_dict` returned.

        Raises
        ------
        ValueError
            The checkpoint is of another seed.
        """
        if state.get("seed", self.seed) != self.seed:
            raise ValueError(f"probing checkpoint of seed {state['seed']}, not {self.seed}")
