"""``torch-msql fit`` factors the log's rows once (fixed features, learning/kept_rows.py): the
results equal those of a fresh least squares on every row each iteration to rounding, and both
reach the Riccati gain computed by scipy (tests/run/test_fit.py's truth)."""

import json

import numpy as np
import pytest

from torch_msql.learning.value_iteration import MultistepQLearner

from test_fit import K_RTOL, rel_error, riccati_K, run_fit, simulate, write_config, write_csv


@pytest.mark.parametrize("seed,samples", [(0, 200), (5, 120)])
def test_fixed_rows_give_todays_results(tmp_path, capsys, monkeypatch, seed, samples):
    log, states = simulate(seed, samples)
    data = write_csv(tmp_path / "log.csv", log)
    cfg = write_config(tmp_path)
    code, out = run_fit(capsys, cfg, data, tmp_path / "fixed")
    assert code == 0, out.err
    monkeypatch.setattr(MultistepQLearner, "fix_rows", lambda self, rows: None)    # today's path
    code, out = run_fit(capsys, cfg, data, tmp_path / "fresh")
    assert code == 0, out.err
    a, b = (json.loads((tmp_path / d / "result.json").read_text()) for d in ("fixed", "fresh"))
    assert a["status"] == b["status"] and a["converged"] == b["converged"]
    # iterations may differ by one where dH meets tol at the rounding level of either solve
    assert abs(a["iterations"][0] - b["iterations"][0]) <= 1
    # K: the same least squares, factored differently (rounding, eps times the conditioning)
    assert rel_error(a["K"][0], np.array(b["K"][0])) < 1e-9
    assert rel_error(a["K"][0], riccati_K(log, states)) < K_RTOL
    assert [h["rank"] for h in a["history"][:3]] == [h["rank"] for h in b["history"][:3]]
