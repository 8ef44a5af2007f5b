"""The report generator: the paper's printed digits, a tiny budget on the paper's config and on
a config that is not the paper's, the comparison link, and bad --out folders."""

import json
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from torch_msql.run.config import apply_overrides, load_config
from torch_msql.studies.report import PAPER, TITLE, Budget, build_report, comparison_link, main
from torch_msql.studies.report.common import half_ulp, paper_mismatch, printed_match

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
TINY = Budget(gammas=(0.009, 0.5), max_iterations=6, bias_multiples=(1,), bias_iterations=4, ro=(40.0, 60.0),
              eval_steps=50, online_steps=(2400, 1300), bursts=False, run_on_s=0.005, run_on_samples=50,
              online_gammas=(0.009,), quick=True)
with warnings.catch_warnings():   # the suite registers `slow` in pyproject; no warning where it does not yet
    warnings.simplefilter("ignore", pytest.PytestUnknownMarkWarning)
    slow = pytest.mark.slow


def test_half_ulp_of_printed_numbers():
    assert half_ulp("0.00077") == pytest.approx(5e-6)
    assert half_ulp("3.828e-5") == pytest.approx(5e-9)
    assert half_ulp("-0.1472") == pytest.approx(5e-5)
    assert printed_match(np.array([0.037681, -0.011075]), ["0.0377", "-0.0111"]).all()
    assert not printed_match(np.array([0.03776]), ["0.0377"]).any()


def test_paper_constants_are_the_printed_ones():
    """Transcribed from paper.txt section 4.2: 6 gains, 7x7 H*, symmetric as printed."""
    assert len(PAPER["K_star"].split()) == 6 and len(PAPER["K3"].split()) == 6
    H = np.array([float(v) for v in PAPER["H_star"].split()]).reshape(7, 7)
    assert np.array_equal(H, H.T)


def test_only_the_papers_config_is_compared_with_its_printed_numbers():
    assert paper_mismatch(load_config(CONFIGS / "paper.yaml")) is None
    assert "cost.gamma" in paper_mismatch(load_config(CONFIGS / "paper_gamma09.yaml"))
    assert "plant.kind" in paper_mismatch(load_config(CONFIGS / "mimo.yaml"))


def test_comparison_link_is_looked_for_beside_the_report(tmp_path, monkeypatch):
    """Relative to the output folder, whatever the current folder holds."""
    out, elsewhere = tmp_path / "out", tmp_path / "cwd"
    (elsewhere / "docs").mkdir(parents=True)
    out.mkdir()
    (elsewhere / "docs" / "comparison.md").write_text("# not beside the report\n")
    monkeypatch.chdir(elsewhere)
    assert comparison_link(out) is None
    assert comparison_link(Path("docs")) is not None            # relative to cwd only when out is there
    (out / "comparison.md").write_text("# beside it\n")
    monkeypatch.chdir(tmp_path)
    assert "(comparison.md)" in comparison_link(out)


def _figures_in_both_formats(out: Path, names):
    for name in names:
        png, pdf = out / "figures" / f"{name}.png", out / "figures" / f"{name}.pdf"
        assert pdf.read_bytes()[:5] == b"%PDF-", name
        with Image.open(png) as im:
            assert im.format == "PNG" and round(im.info["dpi"][0]) == 300, name
            assert im.size[0] >= 7 * 300 - 10, name          # 7 in wide at 300 dpi


@slow
def test_report_on_a_tiny_budget(tmp_path):
    out = tmp_path / "report"
    out.mkdir()
    (out / "comparison.md").write_text("# Kernel learner against the alternatives\n")
    numbers = build_report(load_config(CONFIGS / "paper.yaml"), out, TINY, load_config(CONFIGS / "online.yaml"),
                           config_path="configs/paper.yaml", online_path="configs/online.yaml",
                           work=tmp_path / "work")
    text = (out / "report.md").read_text()
    assert text.startswith(TITLE)
    for heading in ("## (a)", "## (b)", "## (c)", "## (c')", "## (d)", "## (e)", "## (f)", "stabilizing start",
                    "## Figures"):
        assert heading in text
    assert "Skipped" not in text
    assert "[comparison.md](comparison.md)" in text
    table, unstable = text.split("## (c) ")[1].split("## (d)")[0].split("## (c') ")
    methods = ("one-step VI", "multistep VI, beta 1", "multistep VI, beta 4", "policy iteration", "hybrid",
               "identify-then-design")
    for method in methods:
        assert table.count(f"| {method}") == len(TINY.gammas), method
        assert unstable.count(f"| {method}") == (0 if method == "policy iteration" else len(TINY.gammas)), method
    # the open-loop unstable plant from K^0 = 0: policy iteration refused with its message, the hybrid
    # at the Riccati K* within the tiny budget
    assert "policy iteration (Alg. 1): refused before it ran" in unstable
    assert "needs a stabilizing initial gain" in unstable
    assert list(numbers["table_unstable"]["refused"]) == ["policy iteration (Alg. 1)"]
    hybrid = numbers["table_unstable"]["methods"]["hybrid (VI, then PI)"]
    assert all(hybrid["converged"]) and max(hybrid["K_error"]) <= 1e-8
    assert numbers["table"]["methods"]["hybrid (VI, then PI)"]["converged"] == [True, True]
    assert "Quick budget" in text
    # the paper's printed K* and H* against the Riccati solution of the paper's config
    assert numbers["paper"]["K_star_matches_printed"]
    assert numbers["paper"]["H_star_entries_matching"] == 49
    assert numbers["refusal"]["message"].startswith("learner.initial_gain: policy_iteration needs")
    assert numbers["load_step"]["gamma 0.009"]["K_error_after"][0] <= 1e-6
    names = ("fig02_tracking", "fig03_error", "fig04_05_dH", "fig06_gain", "fig07_input", "fig08_probing",
             "fig09_ro_sweep", "fig10_Nj", "load_step_gamma0.009")
    _figures_in_both_formats(out, names)
    for name in names:
        assert f"figures/{name}.png" in text and f"figures/{name}.pdf" in text
    assert any((tmp_path / "work" / "tensorboard").glob("events.out.tfevents.*"))
    assert json.loads((out / "report.json").read_text())["paper"]["H_star_entries"] == 49
    for run in ("config", "table_identify_then_design"):
        assert (tmp_path / "work" / "runs" / run / "result.json").is_file()
    assert not (out / "runs").exists()


@slow
def test_report_command_on_a_config_that_is_not_the_papers(tmp_path, monkeypatch):
    """`torch-msql report --config configs/mimo.yaml --out DIR`: the sections that need the
    paper's experiment or the inverter say why they are skipped; the rest run on the MIMO plant."""
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "r"
    assert main(["--config", str(CONFIGS / "mimo.yaml"), "--out", str(out), "--quick"]) == 0
    text = (out / "report.md").read_text()
    numbers = json.loads((out / "report.json").read_text())
    assert "paper reproduced" not in text.splitlines()[0]
    for key in ("paper", "ro_sweep", "load_step", "tracking"):    # tracking: the inverter's Ro step
        assert "skipped" in numbers[key], key
    assert text.count("Skipped: ") == 4
    for heading in ("## (b)", "## (c)", "## (c')", "## (d)", "## (e)", "stabilizing start"):
        assert heading in text
    assert numbers["bursts"]["features"] == 78           # l = 2*2 + 2*2 + 2 + 2 = 12 entries of z
    assert " ohm" not in text.split("## Policy iteration")[0]
    _figures_in_both_formats(out, ("fig02_tracking", "fig04_05_dH", "fig06_gain", "fig10_Nj"))
    assert not (out / "figures" / "fig09_ro_sweep.png").exists()
    assert any((tmp_path / "runs").glob("report-*/runs/config/result.json"))


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err
    return err


def test_bad_out_is_refused_before_anything_runs(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    config = str(CONFIGS / "paper.yaml")
    (tmp_path / "file").write_text("x")
    assert main(["--config", config, "--out", str(tmp_path / "file" / "below")]) == 2
    assert "is a file" in _one_line_error(capsys)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "report.md").write_text("my notes\n")
    assert main(["--config", config, "--out", str(foreign)]) == 2
    assert "not an output of this study" in _one_line_error(capsys)
    assert (foreign / "report.md").read_text() == "my notes\n"
    assert not (tmp_path / "runs").exists()
    if os.geteuid() != 0:                  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o500)
        try:
            assert main(["--config", config, "--out", str(locked / "sub")]) == 2
            assert "cannot create" in _one_line_error(capsys)
            assert main(["--config", config, "--out", str(locked)]) == 2
            assert "not writable" in _one_line_error(capsys)
        finally:
            locked.chmod(0o700)


def test_set_reaches_the_report(tmp_path, monkeypatch):
    """`torch-msql report --config C --set K=V`: the report runs on C with K=V and cites both."""
    import torch_msql.studies.report as report

    monkeypatch.chdir(tmp_path)
    seen = {}

    def fake(config, out, budget, online, command, **kw):
        seen.update(config=config, budget=budget, command=command, **kw)
        return {"seconds": 0.0}

    monkeypatch.setattr(report, "build_report", fake)
    assert main(["--config", str(CONFIGS / "paper.yaml"), "--set", "cost.gamma=0.5", "--quick"]) == 0
    assert seen["config"] == apply_overrides(load_config(CONFIGS / "paper.yaml"), {"cost.gamma": 0.5})
    assert seen["config_path"].endswith("paper.yaml --set cost.gamma=0.5")
    assert "--set cost.gamma=0.5" in seen["command"] and seen["budget"].quick
