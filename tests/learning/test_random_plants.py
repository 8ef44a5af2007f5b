"""Random plants at the documented settings, each checked against the Riccati truth (issue 9).

The generator, the truth and the K error (on the window vectors the loop can produce) are in
plant_suite.py; benchmarks/random_plants.py prints the same suite as a table. The whole suite,
open-loop unstable plants of order 6-8 learned from K^0 = 0 included, is held to the issue's bar:
at least 98% within 1e-6 (relative), none ok with K worse than 1e-4, the rest with a status that
says what to change.
"""

import pytest
import torch

from plant_suite import make_cases, run_case

pytestmark = pytest.mark.slow

CASES = make_cases(48, seed=2026)
HARD = [c for c in CASES if c.hard_from_zero_gain]


def _says_what_to_change(result) -> bool:
    return result["status"] == "ok" or "learner." in result["message"] or "dtype" in result["message"]


def test_the_suite_covers_the_classes():
    assert len(CASES) >= 48 and len(HARD) >= 5                          # unstable n 6-8 among them
    assert {c.n for c in CASES} == set(range(2, 9))
    assert {c.reference for c in CASES} == {"constant", "harmonic", "two_harmonics"}
    assert any(c.unstable for c in CASES) and any(not c.unstable for c in CASES)
    assert {c.m for c in CASES} == {c.p for c in CASES} == {1, 2, 3}
    assert max(c.gamma for c in CASES) == 0.99
    assert any(c.p * c.problem.window > c.n for c in CASES)           # redundant windows too


def test_random_plants_reach_K_star():
    results = [run_case(c) for c in CASES]
    good = [r for r in results if r["K_error"] <= 1e-6]
    report = "\n".join(f"{r['case'].label}: {r['status']} {r['K_error']:.1e} {r['message'][:160]}"
                       for r in results if r not in good)
    assert len(good) >= 0.98 * len(results), report
    assert not [r for r in results if r["status"] == "ok" and not r["K_error"] <= 1e-4], report
    assert all(_says_what_to_change(r) for r in results), report


def test_float32_pass_says_what_float32_can_and_cannot_do():
    """float32 on the small handled plants: it never claims ok with K worse than 1e-4, and every
    episode that is not ok says why in terms of the precision (precision_limited, or a note that
    names float64)."""
    small = [c for c in CASES if c.n <= 4 and not c.hard_from_zero_gain][:10]
    results = [run_case(c, dtype=torch.float32, max_iterations=40) for c in small]
    assert not [r for r in results if r["status"] == "ok" and not r["K_error"] <= 1e-4]
    assert all(r["status"] == "ok" or "float64" in r["message"] for r in results)
    assert any(r["status"] == "precision_limited" for r in results)
