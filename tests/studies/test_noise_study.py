"""torch-msql noise-study: excess cost against the Riccati optimum, its outputs and its options."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import yaml

from torch_msql.studies import noise_study

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def test_excess_cost_is_zero_at_the_riccati_gain_and_positive_elsewhere():
    """J(K*)/J(K*) - 1 = 0 to rounding; K = 0 and a perturbed K* cost more; NaN gains are inf."""
    config = noise_study.plant_config("paper_gamma09")
    from torch_msql.run.build import build_problem
    K_star = build_problem(config).ground_truth().K
    K = torch.cat([K_star, torch.zeros_like(K_star), 1.1 * K_star, torch.full_like(K_star, float("nan"))])
    config = noise_study.apply_overrides(config, {"noise.measurement": [0.0] * 4})
    excess = noise_study.excess_cost(config, K).tolist()
    assert abs(excess[0]) < 1e-12 and excess[1] > 1e-3 and 0 < excess[2] < excess[1]
    assert excess[3] == float("inf")


def test_bad_methods_are_refused_with_exit_2(tmp_path, capsys):
    assert noise_study.main(["--out", str(tmp_path), "--methods", "value_iteration,magic"]) == 2
    assert "--methods" in capsys.readouterr().err


@pytest.mark.slow
def test_noise_study_on_a_given_config(tmp_path):
    """--config replaces the default plants; noise-free cells sit at K* (excess 0 against the
    Riccati solution), noisy ones above; the outputs and figures are written and replaced."""
    raw = yaml.safe_load((CONFIGS / "unstable.yaml").read_text())
    raw["name"] = "mine"
    path = tmp_path / "mine.yaml"
    path.write_text(yaml.safe_dump(raw))
    out = tmp_path / "out"
    argv = ["--out", str(out), "--config", str(path), "--levels", "0,1e-3", "--rows", "100", "--replicas", "1",
            "--methods", "value_iteration (iv),identify", "--max-iterations", "15", "--error-rows", "300,1200"]
    assert noise_study.main(argv) == 0
    text = (out / "noise.md").read_text()
    assert text.startswith(noise_study.TITLE)
    assert "torch-msql noise-study " + " ".join(argv) in text
    saved = json.loads((out / "noise.json").read_text())
    cells = {(r["method"], r["level"]): r for r in saved["by_level"]}
    assert [r["plant"] for r in saved["by_level"]] == ["mine"] * 4
    for method in ("value_iteration (iv)", "identify"):
        assert abs(cells[method, 0.0]["excess_median"]) < 1e-8 and cells[method, 0.0]["status"] == {"ok": 1}
        assert cells[method, 1e-3]["excess_median"] > cells[method, 0.0]["excess_median"]
    assert sorted(r["rows"] for r in saved["by_rows"]) == [100, 100, 1000, 1000]
    assert {(e["estimator"], e["rows"]) for e in saved["estimator_errors"]} == \
        {(est, rows) for est in ("lstsq", "iv") for rows in (300, 1200)}
    for name in ("noise_excess", "noise_rows", "noise_error_rows"):
        assert (out / "figures" / f"{name}.png").read_bytes()[:4] == b"\x89PNG"
        assert (out / "figures" / f"{name}.pdf").read_bytes()[:5] == b"%PDF-"
    # its own earlier outputs are replaced (by a smaller study: the replacement is what is tested)
    small = ["--out", str(out), "--config", str(path), "--levels", "1e-3", "--rows", "100", "--replicas", "1",
             "--methods", "identify", "--max-iterations", "3", "--error-rows", "300"]
    assert noise_study.main(small) == 0
    again = json.loads((out / "noise.json").read_text())
    assert [r["method"] for r in again["by_level"]] == ["identify"]
    assert "torch-msql noise-study " + " ".join(small) in (out / "noise.md").read_text()
