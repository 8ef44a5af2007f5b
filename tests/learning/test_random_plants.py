"""Random plants at the documented settings, each checked against the Riccati truth (issue 9).

The generator, the truth and the K error (on the window vectors the loop can produce) are in
plant_suite.py; benchmarks/random_plants.py prints the same suite as a table. Classes that wait
for the data side of issue 9 (open-loop unstable plants of order 6-8, and unstable plants whose
first behaviour trajectory under K^0 = 0 outgrows the divergence bound) are run too, but only
held to "no wrong ok, and a status that says what to change".
"""

import pytest
import torch

from plant_suite import make_cases, run_case

pytestmark = pytest.mark.slow

CASES = make_cases(48, seed=2026)
HANDLED = [c for c in CASES if not c.awaits_data_branch]
WAITING = [c for c in CASES if c.awaits_data_branch]


def _says_what_to_change(result) -> bool:
    return result["status"] == "ok" or "learner." in result["message"] or "dtype" in result["message"]


def test_the_suite_covers_the_classes():
    assert len(HANDLED) >= 30
    assert {c.n for c in HANDLED} == set(range(2, 9))
    assert {c.reference for c in HANDLED} == {"constant", "harmonic", "two_harmonics"}
    assert any(c.unstable for c in HANDLED) and any(not c.unstable for c in HANDLED)
    assert {c.m for c in HANDLED} == {c.p for c in HANDLED} == {1, 2, 3}
    assert max(c.gamma for c in HANDLED) == 0.99
    assert any(c.p * c.problem.window > c.n for c in HANDLED)           # redundant windows too


def test_random_plants_reach_K_star():
    results = [run_case(c) for c in HANDLED]
    good = [r for r in results if r["K_error"] <= 1e-6]
    report = "\n".join(f"{r['case'].label}: {r['status']} {r['K_error']:.1e} {r['message'][:160]}"
                       for r in results if r not in good)
    assert len(good) >= 0.98 * len(results), report
    assert not [r for r in results if r["status"] == "ok" and not r["K_error"] <= 1e-4], report
    assert all(_says_what_to_change(r) for r in results), report


def test_classes_awaiting_the_data_branch_fail_plainly():
    results = [run_case(c, max_iterations=30) for c in WAITING]
    assert results
    assert not [r for r in results if r["status"] == "ok" and not r["K_error"] <= 1e-4]
    assert all(_says_what_to_change(r) for r in results)


def test_float32_pass_says_what_float32_can_and_cannot_do():
    """float32 on the small handled plants: it never claims ok with K worse than 1e-4, and every
    episode that is not ok says why in terms of the precision (precision_limited, or a note that
    names float64)."""
    small = [c for c in HANDLED if c.n <= 4][:10]
    results = [run_case(c, dtype=torch.float32, max_iterations=40) for c in small]
    assert not [r for r in results if r["status"] == "ok" and not r["K_error"] <= 1e-4]
    assert all(r["status"] == "ok" or "float64" in r["message"] for r in results)
    assert any(r["status"] == "precision_limited" for r in results)
