"""Eigenvalues that do not abort a run (system/eigen.py): where torch's geev (MKL) fails to
converge, NumPy's answers, and a matrix no routine resolves gives NaN, not an exception. The
truth is NumPy's eigenvalues of the same matrix."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_msql.system import eigen

# The loop map of a window register that MKL's geev could not resolve (a zero gain: four
# eigenvalues at 0), found by benchmarks/bench_scaling.py (order 4, m = p = 2, 4,096 episodes)
# in learning.safety's loop radius; exact bits, as float.hex.
STUCK = [
    ["-0x1.50b197f1cdbc0p-3", "-0x1.00f1081dbd601p-1", "-0x1.ee860f116e09dp-1", "0x1.caccae804ac50p-3",
     "0x1.b5e266d4668fap-1", "-0x1.300b2016093bep-2", "0x1.e865c9dc4fcb0p-5", "0x1.0681edc46bec8p+0"],
    ["0x1.c813c8e73576cp-1", "0x1.58d4f5b8cdd76p-4", "-0x1.f50cab1d4aaa9p-3", "0x1.f4a0e40fc3d86p-3",
     "0x1.fd6aa7aeac786p-3", "-0x1.28a50a92f3215p-2", "0x1.d4bb9d0eb8cfbp-3", "0x1.3f15eafb7a7c2p-2"],
    ["-0x1.37533c121c19cp-7", "0x1.f88c3b8a36930p-7", "0x1.92f648dab3c68p-2", "-0x1.87fb6e81e57d4p-4",
     "0x1.4f767c1724ce6p-1", "0x1.68820d29ab11ep-2", "-0x1.d6f2678ff12a7p-4", "-0x1.19fcfa0dca02ap-2"],
    ["0x1.c147e6f5b3f36p-4", "-0x1.08b233e5438c7p-4", "0x1.a5e295bbba4a1p-3", "-0x1.89c556ec3d60bp-2",
     "0x1.47f330f02b924p-1", "-0x1.a0ee1c6252acfp-2", "0x1.651618728b526p-5", "0x1.567e1a7e814a6p-2"],
    ["0x1.c567cbbeb88a4p-4", "-0x1.8131b8de83e38p-6", "-0x1.68a4fba5d7908p-3", "-0x1.4549fa6659170p-4",
     "-0x1.41146eae42b4ep-3", "-0x1.9cc51b0f86eefp-2", "0x1.efadc20492906p-4", "0x1.2ca0234db8dcbp-2"],
    ["0x1.875a3def70e5fp-4", "-0x1.9fdd4b3eaf1a0p-8", "-0x1.e8a7f6af6e72dp-4", "0x1.cc3fc20338f14p-2",
     "0x1.aba6e70b81bc0p-3", "0x1.44c75c5cb9c09p-1", "-0x1.1203153642782p-3", "-0x1.c31a31291c682p-3"],
    ["0x1.4fc9287d05440p-10", "-0x1.f847be8be2efcp-4", "0x1.2dc5de4f29b27p-3", "0x1.a85d87af5e9cfp-4",
     "-0x1.3056ddb02fe90p-4", "-0x1.83fac2491d0b3p-5", "-0x1.7f930cb1959ddp-2", "0x1.128e9ef3ac799p+0"],
    ["-0x1.98ad53fe642d3p-7", "0x1.463e7fe2bce63p-4", "-0x1.11bd112de5511p-6", "-0x1.f246dfb49a716p-5",
     "-0x1.2b53396278181p-7", "0x1.13a2ce95611e5p-6", "-0x1.0f77ac6d50bbcp-1", "0x1.a061ca17ccdbap-2"],
]


def _stuck() -> torch.Tensor:
    return torch.tensor([[float.fromhex(x) for x in row] for row in STUCK], dtype=torch.float64)


def test_a_matrix_torch_cannot_resolve_gets_an_answer_and_leaves_the_others_alone():
    g = torch.Generator().manual_seed(0)
    others = torch.randn(5, 8, 8, generator=g, dtype=torch.float64)
    M = torch.cat([others[:2], _stuck().unsqueeze(0), others[2:]])
    try:
        torch.linalg.eigvals(M)
        torch_fails = False
    except torch.linalg.LinAlgError:
        torch_fails = True
    radius = eigen.spectral_radius(M)
    # the truth for the stuck one: its characteristic polynomial's roots (NumPy, another route
    # than geev), a complex pair near 0.90 and four at 0
    roots = np.roots(np.poly(_stuck().numpy()))
    assert float(radius[2]) == pytest.approx(np.abs(roots).max(), rel=1e-9)
    assert float(radius[2]) == pytest.approx(0.9, abs=0.01)
    # the others: the numbers torch gives each alone, bit for bit (not those of another routine)
    alone = torch.stack([torch.linalg.eigvals(A).abs().amax() for A in others])
    assert torch.equal(torch.cat([radius[:2], radius[3:]]), alone)
    if not torch_fails:
        pytest.skip("this build's geev converges on the stuck matrix: the fallback was not exercised")


def test_fallbacks_when_torch_fails_and_when_numpy_fails_too(monkeypatch):
    M = torch.stack([torch.diag(torch.tensor([0.5, -2.0], dtype=torch.float64)),
                     torch.tensor([[0.0, 1.0], [-1.0, 0.0]], dtype=torch.float64)])

    def fails(*args, **kwargs):
        raise torch.linalg.LinAlgError("did not converge")
    monkeypatch.setattr(torch.linalg, "eigvals", fails)
    assert eigen.spectral_radius(M).tolist() == pytest.approx([2.0, 1.0], rel=1e-15)
    real = np.linalg.eigvals

    def numpy_fails_on_the_first(A):
        if A.ndim == 3 or np.array_equal(A, M[0].numpy()):
            raise np.linalg.LinAlgError("did not converge")
        return real(A)
    monkeypatch.setattr(np.linalg, "eigvals", numpy_fails_on_the_first)
    radius = eigen.spectral_radius(M)
    assert bool(torch.isnan(radius[0])) and float(radius[1]) == pytest.approx(1.0, rel=1e-15)
