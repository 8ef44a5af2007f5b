"""Every public name (``torch_msql.__all__``) has a numpydoc docstring that documents its signature.

Functions and classes whose constructor takes parameters: a ``Parameters`` section naming every
parameter (``*args`` / ``**settings`` may be named with or without their stars). Dataclasses,
NamedTuples, enums and protocols: an ``Attributes`` section naming every field. Exceptions: a
summary line. The docstrings are parsed with a small regex reader of numpydoc sections (numpydoc
itself is not a dependency); the reader's own tests below show that the check can fail.
"""

from __future__ import annotations

import dataclasses
import enum
import importlib.util
import inspect
import re
from typing import NamedTuple

import pytest

import torch_msql as tm

# A numpydoc section header: its title, then a line of dashes as long as the title.
_HEADER = re.compile(r"^(?P<title>[A-Z][A-Za-z ]*)\n(?P<rule>-+)[ \t]*$", re.MULTILINE)
# An item's header line inside a section: ``name``, ``name : type`` or ``a, b : type``.
_ITEM = re.compile(r"^(?P<names>\*{0,2}\w+(?:, \*{0,2}\w+)*)(?: : .*)?$")


def section(doc: str | None, title: str) -> str | None:
    """The body of the numpydoc section ``title`` of ``doc`` (dedented), or None without one."""
    if not doc:
        return None
    text = inspect.cleandoc(doc)
    headers = [m for m in _HEADER.finditer(text) if len(m.group("rule")) == len(m.group("title"))]
    for i, m in enumerate(headers):
        if m.group("title") == title:
            end = headers[i + 1].start() if i + 1 < len(headers) else len(text)
            return text[m.end():end]
    return None


def section_names(doc: str | None, title: str) -> list[str] | None:
    """The names the items of section ``title`` document (their header lines, not indented)."""
    body = section(doc, title)
    if body is None:
        return None
    names = []
    for line in body.splitlines():
        if line and not line[0].isspace():
            match = _ITEM.match(line.rstrip())
            if match:
                names.extend(match.group("names").split(", "))
    return names


def _signature_names(obj) -> list[str]:
    """The parameters of ``obj``'s signature (a class: its constructor's) other than a method's
    self or cls, the variadic ones with their stars."""
    out = []
    for i, p in enumerate(inspect.signature(obj).parameters.values()):
        if i == 0 and p.name in ("self", "cls"):
            continue
        out.append({p.VAR_POSITIONAL: "*", p.VAR_KEYWORD: "**"}.get(p.kind, "") + p.name)
    return out


def missing_parameters(obj) -> list[str]:
    """The parameters of ``obj``'s signature its docstring's Parameters section does not name
    (all of them where it has no such section); for a class, its class docstring's."""
    documented = section_names(obj.__doc__, "Parameters") or []
    bare = {name.lstrip("*") for name in documented}
    return [name for name in _signature_names(obj) if name not in documented and name.lstrip("*") not in bare]


def fields_of(cls) -> list[str]:
    """The fields an Attributes section documents: a dataclass's or NamedTuple's fields, an
    enum's members, a protocol's annotated attributes."""
    if dataclasses.is_dataclass(cls):
        return [f.name for f in dataclasses.fields(cls)]
    if issubclass(cls, tuple) and hasattr(cls, "_fields"):
        return list(cls._fields)
    if issubclass(cls, enum.Enum):
        return list(cls.__members__)
    return list(getattr(cls, "__annotations__", {}))


def missing_attributes(cls) -> list[str]:
    """The fields of ``cls`` its docstring's Attributes section does not name."""
    documented = section_names(cls.__doc__, "Attributes") or []
    return [name for name in fields_of(cls) if name not in documented]


def kind(obj) -> str:
    """How a public name is checked: ``function``, ``parameters`` (a class with a constructor of
    its own), ``attributes`` (dataclass, NamedTuple, enum, protocol) or ``exception``."""
    if not inspect.isclass(obj):
        return "function"
    if issubclass(obj, BaseException):
        return "exception"
    if (dataclasses.is_dataclass(obj) or (issubclass(obj, tuple) and hasattr(obj, "_fields"))
            or issubclass(obj, enum.Enum) or getattr(obj, "_is_protocol", False)):
        return "attributes"
    return "parameters"


def _public(name: str):
    """``tm.<name>``; the test skipped where it needs an optional extra that is not installed."""
    if name == "CriticLearner":
        pytest.importorskip("lightning")
    return getattr(tm, name)


def _methods(cls):
    """``(name, function)`` of the public methods ``cls`` defines itself (classmethods and
    staticmethods unwrapped)."""
    for attr, value in vars(cls).items():
        func = value.__func__ if isinstance(value, (classmethod, staticmethod)) else value
        if not attr.startswith("_") and inspect.isfunction(func):
            yield attr, func


# -- the public names --------------------------------------------------------------------------
@pytest.mark.parametrize("name", tm.__all__)
def test_public_name_has_a_summary_line(name):
    obj = _public(name)
    doc = inspect.cleandoc(obj.__doc__ or "")
    assert doc.strip(), f"{name} has no docstring"
    assert doc.splitlines()[0].strip(), f"{name}'s docstring does not start with a summary line"


@pytest.mark.parametrize("name", tm.__all__)
def test_public_name_documents_its_parameters_or_fields(name):
    obj = _public(name)
    how = kind(obj)
    if how == "exception":
        return                          # an error takes a message: its summary is enough
    if how == "attributes":
        assert section(obj.__doc__, "Attributes") is not None, f"{name} has no Attributes section"
        assert missing_attributes(obj) == [], f"{name}'s Attributes section misses {missing_attributes(obj)}"
        return
    if not _signature_names(obj):
        return
    assert section(obj.__doc__, "Parameters") is not None, f"{name} has no Parameters section"
    assert missing_parameters(obj) == [], f"{name}'s Parameters section misses {missing_parameters(obj)}"


def test_every_kind_is_checked():
    """The public names fall in the kinds the test knows, and most document parameters."""
    kinds = {name: kind(getattr(tm, name)) for name in tm.__all__ if name != "CriticLearner"}
    assert kinds["learn"] == "function" and kinds["TrackingProblem"] == "parameters"
    assert kinds["LearnerSettings"] == "attributes" and kinds["Window"] == "attributes"
    assert kinds["ConfigError"] == "exception"
    assert sum(k in ("function", "parameters") for k in kinds.values()) >= 20


# -- the main methods --------------------------------------------------------------------------
MAIN_METHODS = [
    (tm.MultistepQLearner, "step"), (tm.MultistepQLearner, "learn"), (tm.MultistepQLearner, "targets"),
    (tm.MultistepQLearner, "solve"), (tm.TrackingProblem, "ground_truth"), (tm.TrackingProblem, "step"),
    (tm.TrackingProblem, "policy"), (tm.TrackingProblem, "initial_state"), (tm.LinearPlant, "from_continuous"),
    (tm.LinearPlant, "ups_inverter"), (tm.LinearPlant, "from_control"), (tm.LinearPlant, "to_control"),
    (tm.LinearPlant, "forward"), (tm.Exosystem, "sinusoid"), (tm.Exosystem, "reference"), (tm.Result, "controller"),
    (tm.Result, "controller_matrices"), (tm.Result, "load"), (tm.BlackBoxPlant, "step_applied"),
    (tm.Probing, "grid"), (tm.WindowedReconstruction, "push"), (tm.BPTTLearner, "step"),
]


@pytest.mark.parametrize("cls, method", MAIN_METHODS, ids=lambda v: getattr(v, "__name__", v))
def test_main_method_documents_parameters_and_returns(cls, method):
    func = dict(_methods(cls))[method]
    if _signature_names(func):
        assert section(func.__doc__, "Parameters") is not None, f"{cls.__name__}.{method} has no Parameters section"
        assert missing_parameters(func) == [], \
            f"{cls.__name__}.{method}'s Parameters section misses {missing_parameters(func)}"
    assert section(func.__doc__, "Returns") is not None, f"{cls.__name__}.{method} has no Returns section"


def test_methods_that_document_parameters_document_them_all():
    """Where a public method of a public class has a Parameters section, it names every parameter."""
    gaps = {}
    for name in tm.__all__:
        if name == "CriticLearner" and importlib.util.find_spec("lightning") is None:
            continue
        obj = getattr(tm, name)
        if not inspect.isclass(obj):
            continue
        for attr, func in _methods(obj):
            if section(func.__doc__, "Parameters") is not None and missing_parameters(func):
                gaps[f"{name}.{attr}"] = missing_parameters(func)
    assert gaps == {}


# -- the reader can fail -----------------------------------------------------------------------
def _documented(a, b, *args, c=1, **options):
    """Summary.

    Parameters
    ----------
    a : int
        The first.
    b, c : float
        Two at once.
    *args
        More.
    **options
        By name.

    Returns
    -------
    int
        Something.
    """


def _one_missing(a, b):
    """Summary.

    Parameters
    ----------
    a : int
        The first; ``b : int`` here is description text, indented, so it does not count.

    Other Parameters
    ----------------
    b : int
        Not the Parameters section.
    """


def _google_style(a):
    """Summary.

    Args:
        a: the first.
    """


class _Settings(NamedTuple):
    """Fields.

    Attributes
    ----------
    x : int
        Documented.
    """

    x: int
    y: int


def test_the_reader_finds_every_documented_parameter():
    assert section_names(_documented.__doc__, "Parameters") == ["a", "b", "c", "*args", "**options"]
    assert missing_parameters(_documented) == []
    assert section(_documented.__doc__, "Returns").strip().startswith("int")


def test_the_check_fails_on_a_missing_parameter():
    assert missing_parameters(_one_missing) == ["b"]
    assert section_names(_one_missing.__doc__, "Other Parameters") == ["b"]


def test_the_check_fails_without_a_numpydoc_section():
    assert section(_google_style.__doc__, "Parameters") is None
    assert missing_parameters(_google_style) == ["a"]


def test_the_check_fails_on_a_missing_attribute():
    assert kind(_Settings) == "attributes"
    assert missing_attributes(_Settings) == ["y"]
