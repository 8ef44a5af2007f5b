"""The package's import graph (benchmarks/tree_counts.py, read from the source): no cycles."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _tree_counts():
    spec = importlib.util.spec_from_file_location("tree_counts", ROOT / "benchmarks" / "tree_counts.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_no_import_cycles_between_the_package_modules():
    assert _tree_counts().counts(ROOT / "torch_msql")["import_cycles"] == []


def test_the_cycle_finder_finds_a_cycle(tmp_path):
    """The check can fail: two modules importing each other (one inside a function) are a cycle."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from .b import g\n")
    (pkg / "b.py").write_text("def g():\n    from . import a\n    return a\n")
    (pkg / "c.py").write_text("import pkg.a\n")
    assert _tree_counts().counts(pkg)["import_cycles"] == [["pkg.a", "pkg.b"]]


def test_the_cycle_finder_sees_a_cycle_through_a_package_init(tmp_path):
    """``pkg/__init__`` imports ``pkg.a``, which takes a name from ``pkg`` itself (the
    "partially initialized module" error): a cycle; a submodule taken from its package is not."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from .a import f\nVALUE = 1\n")
    (pkg / "a.py").write_text("from . import VALUE\n\ndef f():\n    return VALUE\n")
    (pkg / "b.py").write_text("from . import a\n")
    assert _tree_counts().counts(pkg)["import_cycles"] == [["pkg", "pkg.a"]]
