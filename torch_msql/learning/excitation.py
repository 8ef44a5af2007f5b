"""Persistency of excitation of the probing, checked before any data are collected.

Value iteration determines ``K = Huu^-1 Hu,zp`` only if the action ``u[k]`` of each row varies
independently of the row's window ``zp[k] = [ubar; ybar; w[k-N]]``. Under ``K^0 = 0`` every
applied input is the probing itself, so ``[ubar; u[k]]`` is N + 1 consecutive probing values:
the probing must be persistently exciting of order N + 1 per input, jointly with the reference
``w[k-N]`` (a probing that is a linear function of the reference cannot be told from it). A
sum of h harmonics is exciting of order at most 2 h (eq. 47: four harmonics, order 8), so its
N + 1 values obey a fixed linear recurrence once N + 1 > 2 h. Without probing (``signal: none``)
``u = -K zp`` exactly, whatever the gain: no data determine ``Huu``.
"""

from __future__ import annotations

import torch

from ..errors import ConfigError
from ..system.exosystem import Exosystem
from .probing import Probing

__all__ = ["check_excitation", "probing_rank"]

# Singular values of the column-equilibrated excitation matrix below RTOL s_max count as an
# exact linear relation: a recurrence leaves rounding (about 1e-15); real excitation of the
# slowest reference here (50 Hz at 1e-4 s over a few hundred samples) is far above 1e-9.
RTOL = 1e-9


def _rank(M: torch.Tensor) -> torch.Tensor:
    """Numerical rank of each ``(batch, rows, cols)`` matrix after equilibrating its columns."""
    M = M / M.abs().amax(dim=-2, keepdim=True).clamp_min(torch.finfo(M.dtype).tiny)
    s = torch.linalg.svdvals(M)
    return (s > RTOL * s[..., :1]).sum(-1)


def probing_rank(probing: Probing, exo: Exosystem, window: int, steps: int):
    """Ranks over ``steps`` rows k = N .. N + steps - 1 of the stacked
    ``[p[k-N]; ...; p[k]] (m (N + 1))`` and ``w[k-N] (q)``: returns ``(joint, probing alone,
    reference alone)``, each ``(batch,)``. ``probing`` must be a fresh copy (it is consumed)."""
    total = window + steps
    p = torch.stack([probing(k).cpu().double() for k in range(total)], 1)       # (batch, T, m)
    w = [exo.w0.detach().cpu().double()]
    F = exo.F.detach().cpu().double()
    for _ in range(steps - 1):
        w.append(torch.einsum("bij,bj->bi", F, w[-1]))
    W = torch.stack(w, 1)                                                       # (batch, steps, q)
    P = p.unfold(1, window + 1, 1).flatten(2)                                   # (batch, steps, m(N+1))
    return _rank(torch.cat([P, W], -1)), _rank(P), _rank(W)


def check_excitation(signal: str, scale, ninputs: int, exo: Exosystem, window: int,
                     zero_initial_gain: bool) -> None:
    """Raise :class:`ConfigError` when the probing cannot excite what K needs (module text)."""
    zero = torch.as_tensor(scale).reshape(-1) == 0
    if signal == "none" or bool(zero.all()):
        what = "signal: none" if signal == "none" else "scale: 0"
        raise ConfigError(
            f"learner.exploration.{what} adds no probing, so every action is u = -K zp, a "
            "fixed linear function of the window, and no data can determine Huu and hence K "
            "(whatever the initial state or gain); use signal gaussian or paper with scale > 0")
    if bool(zero.any()):
        b = int(torch.nonzero(zero)[0])
        raise ConfigError(f"learner.exploration.scale: the probing of episode {b} is zero (a zero "
                          "reference under exploration.relative?); set exploration.relative: false "
                          "or a nonzero reference")
    if not zero_initial_gain or signal == "gaussian":   # white noise: exciting of every order
        return
    needed = ninputs * (window + 1)
    steps = 4 * (needed + exo.nstates) + 40
    fresh = Probing(signal, 1.0, exo.batch, ninputs, seed=0)
    joint, alone, reference = probing_rank(fresh, exo, window, steps)
    if bool((alone < needed).any()):
        order = int(alone.min()) // ninputs
        raise ConfigError(
            f"learner.exploration.signal: {signal!r} is persistently exciting of order {order} per "
            f"input only, but the window N = {window} and the action need order N + 1 = "
            f"{window + 1}: under K^0 = 0 each action is then a fixed combination of the inputs in "
            f"its window and Huu cannot be determined; use signal gaussian")
    if bool((joint < alone + reference).any()):
        raise ConfigError(
            f"learner.exploration.signal: over the window, {signal!r} probing is a linear "
            "function of the reference state w[k-N] (the reference generates its harmonics), so "
            "under K^0 = 0 it cannot be told from the reference; use signal gaussian")
