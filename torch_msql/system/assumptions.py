"""The method's assumptions on a problem with a model, checked where the problem is built.

:class:`~.problem.TrackingProblem` calls :func:`check_assumptions` on construction, so a script
through ``torch_msql`` and a config through the command line get the same one-line error (each
names the config key to change, which is also the argument of the same name).
"""

from __future__ import annotations

import numpy as np
import torch

from ..errors import ConfigError, PlantError
from .eigen import spectral_radius
from .reconstruction import observability_index

__all__ = ["check_assumptions", "check_stabilizable"]


def check_stabilizable(A: torch.Tensor, B: torch.Tensor, gamma: torch.Tensor) -> None:
    """PBH test of (sqrt(gamma) A, B): every mode with sqrt(gamma)|lambda| >= 1 must be reachable
    from u, else no gain has a finite discounted cost (and the ARE has no stabilizing solution)."""
    A_np, B_np = A.detach().cpu().numpy(), B.detach().cpu().numpy()
    g_np = gamma.detach().cpu().numpy().astype(float).reshape(-1)
    eigs = np.linalg.eigvals(A_np)                  # all episodes in one call, as each one alone
    slow = np.nonzero((np.sqrt(g_np)[:, None] * np.abs(eigs) >= 1 - 1e-12).any(-1))[0]
    for b in slow.tolist():                         # only episodes with a mode to test
        a, bb, g = A_np[b], B_np[b], float(g_np[b])
        n = a.shape[0]
        for lam in eigs[b]:
            if np.sqrt(g) * abs(lam) < 1 - 1e-12:
                continue
            M = np.concatenate([a - lam * np.eye(n), bb.astype(complex)], axis=1)
            s = np.linalg.svd(M, compute_uv=False)
            if s[-1] <= 1e-9 * max(s[0], 1e-300) or s.shape[0] < n:
                raise PlantError(
                    f"plant: (A, B) is not stabilizable under the discount (episode {b}): the mode "
                    f"lambda = {lam:.6g} of A has sqrt(gamma)|lambda| = {np.sqrt(g) * abs(lam):.4g} >= 1 and "
                    "u cannot move it (rank [A - lambda I, B] < n); check plant.B, or make "
                    f"cost.gamma < {1 / abs(lam) ** 2:.4g}".replace("\n", " "))


def check_assumptions(plant, exo, gamma: torch.Tensor, window: int, what: str = "(A, C)") -> None:
    """Observability, the window, the discount and stabilizability of ``plant`` (a
    :class:`~.plant.LinearPlant`), ``exo``, ``gamma (batch,)`` and the window N: a
    :class:`PlantError` or :class:`ConfigError` naming the key to change, else nothing. ``what``
    names the pair in the messages (the servo formulation's error system); an exosystem without
    state (that error system's) has no discount to check."""
    index = observability_index(plant.A, plant.C)
    if (index == 0).any():
        b = int(torch.nonzero(index == 0)[0])
        raise PlantError(f"plant: {what} is not observable (episode {b}); the state cannot be "
                         "reconstructed from input/output data, so output feedback cannot learn it")
    if window < int(index.max()):
        raise ConfigError(f"learner.window: {window} is shorter than the observability index "
                          f"{int(index.max())} of {what}; set learner.window (the problem's window) "
                          f">= {int(index.max())}")
    rho = torch.sqrt(gamma) * spectral_radius(exo.F) if exo.nstates else torch.zeros_like(gamma)
    if (rho >= 1 - 1e-12).any():
        b = int(torch.nonzero(rho >= 1 - 1e-12)[0])
        raise PlantError(f"cost.gamma: sqrt(gamma) F is not stable (episode {b}: spectral radius "
                         f"{float(rho[b]):.6f}); the discounted cost of tracking is infinite. Use "
                         "gamma < 1 for a persistent reference such as a sinusoid, or cost.formulation: servo "
                         "(gamma 1 allowed)")
    check_stabilizable(plant.A, plant.B, gamma)
