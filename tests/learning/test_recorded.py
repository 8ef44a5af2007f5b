"""Bellman rows from a log: the windows are those the simulator's reconstruction builds."""

import torch

from torch_msql.learning.recorded import fit_exosystem, missing_excitation, recorded_problem, recorded_transitions
from torch_msql.system.exosystem import Exosystem
from torch_msql.system.reconstruction import WindowedReconstruction

DT = torch.float64


def _log(batch=2, T=60, m=2, p=1, seed=0):
    g = torch.Generator().manual_seed(seed)
    exo = Exosystem.sinusoid(50.0, 1.0, 0.3, 1e-3)
    w = [exo.w0.expand(batch, 2)]
    for _ in range(T - 1):
        w.append(exo(w[-1]))
    w = torch.stack(w, 1)                                                   # (batch, T, 2)
    u = torch.randn(batch, T, m, generator=g, dtype=DT)
    y = torch.randn(batch, T, p, generator=g, dtype=DT)
    return u, y, exo.reference(w), w


def test_rows_match_the_window_the_simulator_pushes():
    u, y, r, w = _log()
    N = 3
    exo, res_w, res_r = fit_exosystem(w, r)
    assert float(res_w.max()) < 1e-12 and float(res_r.max()) < 1e-12
    problem = recorded_problem(exo, 2, 0.5, torch.tensor([[2.0, 0.1], [0.1, 1.0]], dtype=DT),
                               torch.tensor([0.9, 0.8], dtype=DT), N)
    data, scale = recorded_transitions(problem, u, y, r, w)
    recon = WindowedReconstruction(N, 2, 1, 2)
    window = recon.empty(2, dtype=DT)
    for k in range(u.shape[1]):
        if k >= N:                      # zp[k]: the samples before k, newest first
            row = k - N
            if row < data.z.shape[1]:
                assert torch.equal(data.z[:, row, :-2], recon(window))
                assert torch.equal(data.z[:, row, -2:], u[:, k])
                e, uk = y[:, k] - r[:, k], u[:, k]
                U = 0.5 * (e ** 2).sum(-1) + torch.einsum("bi,ij,bj->b", uk, problem.R[0], uk)
                assert torch.allclose(data.cost[:, row], U, rtol=1e-14, atol=0)
            if row >= 1:
                assert torch.equal(data.zp_end[:, row - 1], recon(window))
        window = recon.push(window, u[:, k], y[:, k], w[:, k])
    assert data.z.shape[1] == u.shape[1] - N and torch.equal(data.discount, problem.gamma)
    assert torch.equal(scale, torch.cat([data.z[..., :-2], data.zp_end], 1).abs().flatten(1).amax(-1))


def test_missing_excitation_names_a_repeated_input():
    u, y, r, w = _log(T=120)
    exo, _, _ = fit_exosystem(w, r)
    problem = recorded_problem(exo, 2, 1.0, 1.0, torch.tensor([0.9, 0.9], dtype=DT), 2)
    assert missing_excitation(problem, recorded_transitions(problem, u, y, r, w)[0]) == []
    u[1, :, 1] = 0.7                                           # episode 1: u2 constant
    found = missing_excitation(problem, recorded_transitions(problem, u, y, r, w)[0])
    assert [b for b, _ in found] == [1] and "u2(k) - u2(k-1) = 0" in found[0][1]
