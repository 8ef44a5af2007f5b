"""The config's value checkers and schema types: each checker returns the normalized value or raises
:class:`~torch_msql.errors.ConfigError` naming the key (``where``); :class:`Field` and
:class:`Section` describe a key and a section. Used by the schema (:mod:`.config`) and by the
registries that declare their own keys (:mod:`.plant_kinds`)."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..errors import ConfigError
from ..learning.kept_rows import parse_reuse


REQUIRED = object()


# -- value checkers: each returns the normalized value or raises ConfigError ------------------
def _type_name(value) -> str:
    return type(value).__name__


_EXPONENT_FORM = re.compile(r"^[-+]?([0-9]+\.?[0-9]*|\.[0-9]+)[eE][-+]?[0-9]+$")


def _number(value, where):
    if isinstance(value, bool):
        raise ConfigError(f"{where}: expected a number, got a boolean ({value!r})")
    if isinstance(value, str):
        # PyYAML (YAML 1.1) reads exponent forms such as 1e-10 or 1.0e10 as strings: those alone are
        # read as numbers; any other string ("0.01" in quotes, "abc") is refused
        if not _EXPONENT_FORM.match(value.strip()):
            raise ConfigError(f"{where}: expected a number, got the string {value!r} (write it without "
                              "quotes)")
        value = float(value)
    if not isinstance(value, (int, float)):
        raise ConfigError(f"{where}: expected a number, got {_type_name(value)} ({value!r})")
    if not math.isfinite(value):
        raise ConfigError(f"{where}: must be finite, got {value!r}")
    return float(value)


def as_float(value, where):
    return _number(value, where)


def as_int(value, where):
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{where}: expected an integer, got {_type_name(value)} ({value!r})")
    return int(value)


def as_str(value, where):
    if not isinstance(value, str):
        raise ConfigError(f"{where}: expected a string, got {_type_name(value)} ({value!r})")
    return value


def as_reuse(value, where):
    """``learner.reuse``: all, none, auto, ``window N`` or an integer N (normalized to a string)."""
    return parse_reuse(value, where)


def as_bool(value, where):
    if not isinstance(value, bool):
        raise ConfigError(f"{where}: expected true or false, got {_type_name(value)} ({value!r})")
    return value


def _short(value, limit: int = 120) -> str:
    """repr of a config value, cut so that a message stays one readable line."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _has_bool(value) -> bool:
    if isinstance(value, (list, tuple)):
        return any(_has_bool(v) for v in value)
    return isinstance(value, bool)


def _strings(value) -> list[str]:
    if isinstance(value, (list, tuple)):
        return [s for v in value for s in _strings(v)]
    return [value] if isinstance(value, str) else []


def _array(value, where) -> np.ndarray:
    if _has_bool(value):            # numpy would read true as 1.0
        raise ConfigError(f"{where}: expected numbers, got a boolean in {_short(value)}")
    quoted = [t for t in _strings(value) if not _EXPONENT_FORM.match(t.strip())]
    if quoted:                      # numpy would read "0.01" as 0.01 (see _number)
        raise ConfigError(f"{where}: expected numbers, got the string {quoted[0]!r} in {_short(value)} "
                          "(write it without quotes)")
    try:
        arr = np.array(value, dtype=float)
    except (ValueError, TypeError):
        raise ConfigError(f"{where}: expected numbers in nested lists of equal length, got "
                          f"{_short(value)}") from None
    if arr.dtype == object or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{where}: expected finite numbers, got {_short(value)}")
    return arr


def _one_or_batch(value, where, ndim: int, what: str):
    """An array of ``ndim`` dimensions, or a list of them (one per episode), none of them empty."""
    arr = _array(value, where)
    if arr.ndim not in (ndim, ndim + 1) or 0 in arr.shape:
        raise ConfigError(f"{where}: expected {what}, got an array of shape {arr.shape}")
    return arr.tolist()


def as_matrix_or_batch(value, where):
    """A matrix ``[[...]]`` or a list of matrices (one per episode)."""
    return _one_or_batch(value, where, 2, "a matrix [[...], ...] or a list of matrices")


def as_vector_or_batch(value, where):
    """A vector ``[...]`` or a list of vectors (one per episode)."""
    return _one_or_batch(value, where, 1, "a vector [...] or a list of vectors")


def as_weight(value, where):
    """A positive scalar (times identity) or a symmetric positive definite matrix."""
    arr = _array(value, where)
    if arr.ndim == 0:
        if arr <= 0:
            raise ConfigError(f"{where}: must be positive definite, got {float(arr)!r}")
        return float(arr)
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise ConfigError(f"{where}: expected a scalar or a square matrix, got shape {arr.shape}")
    if not np.allclose(arr, arr.T, rtol=1e-12, atol=1e-14):
        raise ConfigError(f"{where}: must be symmetric")
    eig = np.linalg.eigvalsh(arr)
    if eig.min() <= 0:
        raise ConfigError(f"{where}: must be positive definite (smallest eigenvalue {eig.min():.3g})")
    return arr.tolist()


def as_number_or_matrix(value, where):
    """A number, a matrix, or a list of matrices."""
    if isinstance(value, (int, float, str)) and not isinstance(value, bool):
        return _number(value, where)
    return as_matrix_or_batch(value, where)


def _one_or_list(check, value, where):
    """``check(value, where)``, or a non-empty list of such values, each checked (one episode per
    value)."""
    if isinstance(value, list):
        if not value:
            raise ConfigError(f"{where}: the list is empty")
        return [check(v, f"{where}[{i}]") for i, v in enumerate(value)]
    return check(value, where)


def as_number_or_list(value, where):
    """A number or a list of numbers (one episode per value)."""
    return _one_or_list(_number, value, where)


def as_mapping(value, where):
    if not isinstance(value, dict) or not value:
        raise ConfigError(f"{where}: expected a non-empty mapping of keys, got {_type_name(value)} "
                          f"({value!r})")
    return dict(value)


def as_sizes(value, where):
    """A non-empty list of positive integers (hidden layer sizes)."""
    if not isinstance(value, list) or not value:
        raise ConfigError(f"{where}: expected a non-empty list of layer sizes such as [64, 64], got "
                          f"{_type_name(value)} ({value!r})")
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(f"{where}[{i}]: expected a positive integer, got {v!r}")
    return list(value)


def as_kwargs(value, where):
    """Keyword arguments: a mapping with string keys (may be empty)."""
    if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
        raise ConfigError(f"{where}: expected a mapping of keyword arguments such as {{Ro: 50.0}}, got "
                          f"{_type_name(value)} ({_short(value)})")
    return dict(value)


def as_kwargs_or_list(value, where):
    """Keyword arguments, or a non-empty list of them (one per env)."""
    return _one_or_list(as_kwargs, value, where)


def optional(checker):
    def check(value, where):
        return None if value is None else checker(value, where)
    return check


@dataclass
class Field:
    check: Callable[[Any, str], Any]
    default: Any = REQUIRED
    doc: str = ""
    choices: tuple | None = None
    bounds: tuple | None = None          # (low, high, low_open, high_open)


@dataclass
class Section:
    fields: dict[str, Any]
    doc: str = ""
    kinds: dict[str, dict[str, Field]] = field(default_factory=dict)   # keyed by `kind`


POS = (0.0, math.inf, True, True)
