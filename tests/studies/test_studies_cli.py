"""compare and noise-study: the shipped presets, --config, and --out refused with exit 2."""

import json
import os
import warnings
from pathlib import Path

import pytest

from torch_msql.run.config import apply_overrides, load_config
from torch_msql.studies import compare, noise_study
from torch_msql.studies.presets import NAMES, load_preset

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
PRESETS = Path(compare.__file__).parent / "presets"
with warnings.catch_warnings():   # the suite registers `slow` in pyproject; no warning where it does not yet
    warnings.simplefilter("ignore", pytest.PytestUnknownMarkWarning)
    slow = pytest.mark.slow


@pytest.mark.parametrize("name", NAMES)
def test_presets_are_the_committed_configs(name):
    """The package's copies (what an installed wheel runs) equal configs/."""
    assert (PRESETS / f"{name}.yaml").read_text() == (CONFIGS / f"{name}.yaml").read_text()
    assert load_preset(name) == load_config(CONFIGS / f"{name}.yaml")


def _without(config, *keys):
    return {k: v for k, v in config.items() if k not in keys}


def test_compare_runs_the_configs_it_cites():
    """From the paper's base: the kernel row at gamma 0.9 is configs/paper_gamma09.yaml, the critic
    row configs/critic_gamma09.yaml with the iteration limit given, the BPTT row bptt_gamma09.yaml."""
    rows = {(c["gamma"], c["label"]): c["config"] for c in compare.cases(load_preset("paper"), [0.009, 0.9], 7)}
    kernel = rows[(0.9, "kernel VI (the config's probing)")]
    assert _without(kernel, "name") == _without(load_config(CONFIGS / "paper_gamma09.yaml"), "name")
    critic = rows[(0.9, "critic: MLP Q + linear actor")]
    want = apply_overrides(load_config(CONFIGS / "critic_gamma09.yaml"), {"learner.max_iterations": 7})
    assert _without(critic, "name") == _without(want, "name")
    bptt = rows[(0.009, "BPTT, L-BFGS (knows the model)")]
    assert _without(bptt, "name") == _without(load_config(CONFIGS / "bptt.yaml"), "name")
    assert rows[(0.009, "BPTT, Adam (knows the model)")]["learner"]["bptt"]["optimizer"] == "adam"
    assert (0.9, "BPTT, Adam (knows the model)") not in rows


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("study, md", [(compare, "comparison.md"), (noise_study, "noise.md")])
def test_bad_out_is_refused_with_exit_2(study, md, tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    assert study.main(["--out", str(tmp_path / "file" / "below")]) == 2
    assert "is a file" in _err(capsys)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / md).write_text("# my own notes\n")
    assert study.main(["--out", str(foreign)]) == 2
    assert "not an output of this study" in _err(capsys)
    assert (foreign / md).read_text() == "# my own notes\n"
    if os.geteuid() != 0:                  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o500)
        try:
            assert study.main(["--out", str(locked / "sub")]) == 2
            assert "cannot create" in _err(capsys)
            assert study.main(["--out", str(locked)]) == 2
            assert "not writable" in _err(capsys)
        finally:
            locked.chmod(0o700)


def test_bad_options_are_refused_with_exit_2(tmp_path, capsys):
    assert compare.main(["--out", str(tmp_path), "--gammas", "0.9,x"]) == 2
    assert "--gammas" in _err(capsys)
    assert compare.main(["--out", str(tmp_path / "empty"), "--replot"]) == 2
    assert "comparison.json" in _err(capsys)
    assert compare.main(["--out", str(tmp_path), "--config", str(tmp_path / "missing.yaml")]) == 2
    _err(capsys)
    assert noise_study.main(["--out", str(tmp_path), "--kinds", "thermal"]) == 2
    assert "--kinds" in _err(capsys)


@slow
def test_compare_writes_its_outputs(tmp_path):
    out = tmp_path / "out"
    assert compare.main(["--out", str(out), "--gammas", "0.009", "--critic-iterations", "1"]) == 0
    text = (out / "comparison.md").read_text()
    assert text.startswith(compare.TITLE) and "torch-msql compare --out" in text
    assert (out / "comparison.pdf").read_bytes()[:5] == b"%PDF-"
    saved = json.loads((out / "comparison.json").read_text())
    kernel = next(r for r in saved["results"] if r["label"].startswith("kernel VI (the config"))
    assert kernel["K_error"] < 1e-8 and kernel["status"] == "ok"
    assert compare.main(["--out", str(out), "--replot"]) == 0
    assert (out / "comparison.md").read_text() == text


def test_set_reaches_the_compare_base(tmp_path, monkeypatch, capsys):
    """--set applies to the preset (no --config) or to --config; --replot refuses it."""
    seen = {}
    monkeypatch.setattr(compare, "compare", lambda base, out, *a, **kw: seen.update(base=base, **kw))
    assert compare.main(["--out", str(tmp_path / "a"), "--set", "cost.R=0.01"]) == 0
    assert seen["base"] == apply_overrides(load_preset("paper"), {"cost.R": 0.01})
    assert "`cost.R=0.01`" in seen["base_name"] and "--set cost.R=0.01" in seen["command"]
    assert compare.main(["--out", str(tmp_path / "b"), "--config", str(CONFIGS / "unstable.yaml"),
                         "--set", "cost.gamma=0.5"]) == 0
    assert seen["base"] == apply_overrides(load_config(CONFIGS / "unstable.yaml"), {"cost.gamma": 0.5})
    assert compare.main(["--out", str(tmp_path / "a"), "--replot", "--set", "cost.R=0.01"]) == 2
    assert "--replot" in _err(capsys)
    assert compare.main(["--out", str(tmp_path / "a"), "--set", "cost.nope=1"]) == 2
    assert "cost.nope" in _err(capsys)
