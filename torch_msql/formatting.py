"""Numbers for JSON and for text, written one way in every layer: a value that is not finite
(NaN, Inf) or missing (None) is ``null`` in JSON and ``n/a`` in text."""

from __future__ import annotations

import json
import math

import torch
import yaml

__all__ = ["json_floats", "json_text", "JsonRecord", "record_json", "yaml_text", "fmt_number"]


def json_floats(t: torch.Tensor) -> list | float | None:
    """A tensor as nested lists of floats of the same shape, NaN and Inf as None (strict JSON)."""
    def clean(v):
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v if math.isfinite(v) else None
    t = t.detach().cpu().double()
    if bool(torch.isfinite(t).all()):           # the common case: nothing to replace
        return t.tolist()
    return clean(t.tolist())


class JsonRecord(dict):
    """A mapping written as JSON more than once and never changed once made (a history record:
    its line of history.jsonl, then its line in result.json): encoded once, on first use."""

    __slots__ = ("_text",)

    def json(self) -> str:
        """``json.dumps(self)``, made once."""
        try:
            return self._text
        except AttributeError:
            self._text = json.dumps(self, allow_nan=True)
            return self._text


def record_json(obj) -> str:
    """``json.dumps(obj)`` (default separators, NaN allowed), the kept text of a :class:`JsonRecord`."""
    return obj.json() if isinstance(obj, JsonRecord) else json.dumps(obj, allow_nan=True)


def json_text(obj) -> str:
    """``obj`` as JSON text with C-encoder speed (``json.dumps`` with ``indent`` runs in pure
    Python: seconds for a result of 4,096 episodes): one line per top-level key, and one per
    element of a top-level list of mappings (the history, the per-episode details)."""
    if not isinstance(obj, dict):
        return json.dumps(obj, allow_nan=True) + "\n"

    def value(v):
        if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            return "[\n  " + ",\n  ".join(record_json(x) for x in v) + "\n ]"
        return json.dumps(v, allow_nan=True)
    body = ",\n".join(f" {json.dumps(str(k))}: {value(v)}" for k, v in obj.items())
    return "{\n" + body + "\n}\n"


def yaml_text(obj, sort_keys: bool = False) -> str:
    """``yaml.safe_dump(obj, sort_keys=...)``, by libyaml's emitter where PyYAML has it (the same
    text, measured on every shipped config, several times faster)."""
    dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
    return yaml.dump(obj, Dumper=dumper, sort_keys=sort_keys)


def fmt_number(v: float | None, spec: str = ".3g") -> str:
    """``format(v, spec)``, or ``n/a`` for None, NaN and Inf."""
    return "n/a" if v is None or not math.isfinite(v) else format(v, spec)
