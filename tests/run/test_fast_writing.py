"""Fast JSON and YAML writing (formatting.json_text, yaml_text): the same content as the slow
writers, so results read back equal and config fingerprints do not change."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
import yaml

from torch_msql.formatting import json_floats, json_text, yaml_text
from torch_msql.run.config import load_config

CONFIGS = sorted((Path(__file__).resolve().parents[2] / "configs").glob("*.yaml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_yaml_text_is_safe_dump(path):
    config = load_config(path)
    for sort_keys in (False, True):
        assert yaml_text(config, sort_keys=sort_keys) == yaml.safe_dump(config, sort_keys=sort_keys)


def test_json_text_reads_back_as_the_object():
    obj = {"name": "x", "H": [[1.0, 2.5e-300], [None, -0.0]], "history": [{"dH": [1e-3, None]}, {"dH": [2.0]}],
           "evaluation": None, "nested": {"a": [1, 2]}, "status_detail": [{"message": "NaN or Inf in the data"}]}
    assert json.loads(json_text(obj)) == obj
    assert json.loads(json_text([1, 2])) == [1, 2]


def test_json_floats_replaces_what_is_not_finite():
    t = torch.tensor([[1.0, math.nan], [math.inf, -2.0]], dtype=torch.float64)
    assert json_floats(t) == [[1.0, None], [None, -2.0]]
    assert json_floats(torch.tensor([0.1, 3.0])) == [float(torch.tensor(0.1)), 3.0]


def test_a_json_record_is_written_as_json_dumps_writes_the_plain_dict():
    """History records (JsonRecord: their text made once, for history.jsonl and result.json)
    give the same text as the plain dicts through json.dumps, alone and inside json_text."""
    from torch_msql.formatting import JsonRecord, record_json
    plain = [{"iteration": 1, "dH": [1e-3, None, 2.5e-300], "rank": [28, 27], "phase": ["vi", None]},
             {"iteration": 2, "dH": [float("nan")], "cond": [1e16]}]
    records = [JsonRecord(r) for r in plain]
    assert [record_json(r) for r in records] == [json.dumps(r) for r in plain]
    assert record_json(records[0]) is record_json(records[0])          # made once
    obj = {"name": "x", "history": plain}
    assert json_text({**obj, "history": records}) == json_text(obj)
    assert json.dumps(records) == json.dumps(plain)
