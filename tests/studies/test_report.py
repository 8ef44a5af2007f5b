"""The report generator on a tiny budget, and its comparison with the paper's printed digits."""

import json

import numpy as np
import pytest

from torch_msql.run.config import load_config
from torch_msql.studies.report import PAPER, Budget, _half_ulp, _printed_match, build_report, publish

TINY = Budget(gammas=(0.009, 0.5), max_iterations=6, bias_samples=(30,), bias_iterations=4, ro=(40.0, 60.0),
              eval_steps=50, online_steps=(2400, 1300), bursts=False, run_on_s=0.005, online_gammas=(0.009,),
              quick=True)


def test_half_ulp_of_printed_numbers():
    assert _half_ulp("0.00077") == pytest.approx(5e-6)
    assert _half_ulp("3.828e-5") == pytest.approx(5e-9)
    assert _half_ulp("-0.1472") == pytest.approx(5e-5)
    assert _printed_match(np.array([0.037681, -0.011075]), ["0.0377", "-0.0111"]).all()
    assert not _printed_match(np.array([0.03776]), ["0.0377"]).any()


def test_report_on_a_tiny_budget(tmp_path):
    out = tmp_path / "report"
    numbers = build_report(load_config("configs/paper.yaml"), out, TINY, load_config("configs/online.yaml"))
    text = (out / "report.md").read_text()
    for heading in ("## (a)", "## (b)", "## (c)", "## (d)", "## (e)", "## (f)", "stabilizing start", "## Figures"):
        assert heading in text
    for method in ("one-step VI", "multistep VI, beta 1", "multistep VI, beta 4", "policy iteration",
                   "identify-then-design"):
        assert text.count(f"| {method}") == len(TINY.gammas)
    assert "Quick budget" in text
    # the paper's printed K* and H* against the Riccati solution of the paper's config
    assert numbers["paper"]["K_star_matches_printed"]
    assert numbers["paper"]["H_star_entries_matching"] == 49
    assert numbers["refusal"]["message"].startswith("learner.initial_gain: policy_iteration needs")
    assert numbers["load_step"]["gamma 0.009"]["K_error_after"][0] <= 1e-6
    for name in ("fig02_tracking", "fig03_error", "fig04_05_dH", "fig06_gain", "fig07_input", "fig08_probing",
                 "fig09_ro_sweep", "fig10_Nj", "load_step_gamma0.009"):
        png = out / "figures" / f"{name}.png"
        assert png.is_file() and 5_000 < png.stat().st_size < 200_000, name
        assert f"figures/{name}.png" in text
    assert any((out / "tensorboard").glob("events.out.tfevents.*"))
    assert json.loads((out / "report.json").read_text())["paper"]["H_star_entries"] == 49
    for run in ("paper", "table_identify_then_design"):
        assert (out / "runs" / run / "result.json").is_file()
    publish(out, tmp_path / "docs")
    assert (tmp_path / "docs" / "report.md").read_text() == text
    assert len(list((tmp_path / "docs" / "figures").glob("*.png"))) == len(list((out / "figures").glob("*.png")))


def test_paper_constants_are_the_printed_ones():
    """Transcribed from paper.txt section 4.2: 6 gains, 7x7 H*, symmetric as printed."""
    assert len(PAPER["K_star"].split()) == 6 and len(PAPER["K3"].split()) == 6
    H = np.array([float(v) for v in PAPER["H_star"].split()]).reshape(7, 7)
    assert np.array_equal(H, H.T)
