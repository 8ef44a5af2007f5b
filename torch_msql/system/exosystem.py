"""The reference generator (exosystem) w[k+1] = F w[k], r[k] = Cr w[k].

Shapes, batch first: ``F (batch, q, q)``, ``Cr (batch, p, q)``, ``w0 (batch, q)``. The state w
(dimension q) and the reference output r (dimension p) are different objects (SPEC section 1).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .plant import _as_batch, as_floating, batched_matvec

__all__ = ["Exosystem"]


class Exosystem(nn.Module):
    """A batch of autonomous linear reference generators ``w[k+1] = F w[k]``, ``r[k] = Cr w[k]``.

    The arguments are tensors or array-likes, converted to one dtype as
    :class:`~.plant.LinearPlant`'s matrices are. An argument without the batch dimension (or with
    a batch of one) is shared by every episode; the batch is the largest of the three.

    Parameters
    ----------
    F : torch.Tensor or array_like
        ``(batch, q, q)`` or ``(q, q)``: the generator's state transition.
    w0 : torch.Tensor or array_like
        ``(batch, q)`` or ``(q,)``: the initial reference state.
    Cr : torch.Tensor or array_like
        ``(batch, p, q)`` or ``(p, q)``: the reference output map, ``r = Cr w``.

    Raises
    ------
    ValueError
        The shapes do not fit (q differs between ``F``, ``w0`` and ``Cr``).
    ConfigError
        A matrix is not numeric, or of a dtype the method does not compute in (float16,
        bfloat16, complex).
    """

    def __init__(self, F: torch.Tensor, w0: torch.Tensor, Cr: torch.Tensor):
        super().__init__()
        F, w0, Cr = as_floating(("F", "w0", "Cr"), F, w0, Cr)     # one dtype, as LinearPlant's
        F = F if F.dim() == 3 else F.unsqueeze(0)
        w0 = w0 if w0.dim() == 2 else w0.unsqueeze(0)
        Cr = Cr if Cr.dim() == 3 else Cr.unsqueeze(0)
        batch = max(F.shape[0], w0.shape[0], Cr.shape[0])
        q = F.shape[-1]
        if F.shape[-2] != q or w0.shape[-1] != q or Cr.shape[-1] != q:
            raise ValueError(
                f"exosystem shapes do not fit: F {tuple(F.shape)}, w0 {tuple(w0.shape)}, Cr {tuple(Cr.shape)}"
            )
        self.register_buffer("F", F.expand(batch, q, q).clone())
        self.register_buffer("w0", w0.expand(batch, q).clone())
        self.register_buffer("Cr", Cr.expand(batch, Cr.shape[-2], q).clone())

    @classmethod
    def sinusoid(cls, freq_hz, amplitude, phase, T, dtype=torch.float64, device=None) -> "Exosystem":
        """``r(t) = amplitude sin(2 pi f t + phase)`` sampled every ``T`` seconds.

        ``F = expm([[0, w], [-w, 0]] T)`` (a rotation), ``w0 = amplitude [sin phase, cos phase]``,
        ``Cr = [1, 0]``. Any argument may be a list (one episode per value); scalars are shared.

        Parameters
        ----------
        freq_hz : float or array_like
            Scalar or ``(batch,)``: the frequency f in Hz.
        amplitude : float or array_like
            Scalar or ``(batch,)``: the amplitude of r.
        phase : float or array_like
            Scalar or ``(batch,)``: the phase at t = 0, in radians.
        T : float or array_like
            Scalar or ``(batch,)``: the sampling period in seconds.
        dtype : torch.dtype
            Of the matrices (default float64).
        device : torch.device or str, optional
            Of the matrices (default the CPU).

        Returns
        -------
        Exosystem
            q = 2, p = 1: ``F (batch, 2, 2)``, ``w0 (batch, 2)``, ``Cr (batch, 1, 2)``.

        Raises
        ------
        ConfigError
            An argument is not numeric.
        """
        args = [_as_batch(v, dtype, device, name)
                for v, name in zip((freq_hz, amplitude, phase, T), ("freq_hz", "amplitude", "phase", "T"))]
        f, amp, ph, T = torch.broadcast_tensors(*args)
        angle = 2 * math.pi * f * T
        c, s = torch.cos(angle), torch.sin(angle)
        F = torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], -2)
        w0 = amp.unsqueeze(-1) * torch.stack([torch.sin(ph), torch.cos(ph)], -1)
        Cr = torch.tensor([[1.0, 0.0]], dtype=dtype, device=device).expand(f.shape[0], 1, 2)
        return cls(F, w0, Cr)

    @property
    def batch(self) -> int:
        """The number of episodes."""
        return self.F.shape[0]

    @property
    def nstates(self) -> int:
        """q, the dimension of the reference state w."""
        return self.F.shape[-1]

    def reference(self, w: torch.Tensor) -> torch.Tensor:
        """The reference output ``r = Cr w``.

        Parameters
        ----------
        w : torch.Tensor
            ``(batch, *S, q)``: reference states (``*S``: any extra parallel dimensions).

        Returns
        -------
        torch.Tensor
            ``r (batch, *S, p)``.
        """
        return batched_matvec(self.Cr, w)

    def forward(self, w: torch.Tensor) -> torch.Tensor:
        """One step of the generator, ``w_next = F w``.

        Parameters
        ----------
        w : torch.Tensor
            ``(batch, *S, q)``: reference states.

        Returns
        -------
        torch.Tensor
            ``w_next (batch, *S, q)``.
        """
        return batched_matvec(self.F, w)
