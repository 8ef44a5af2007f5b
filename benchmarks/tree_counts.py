"""Counts of the package's structure, read from the source (no import): the figures issue 18 asks for.

    python benchmarks/tree_counts.py [--root torch_msql]

Prints the import cycles between the package's modules (every ``import`` statement, function-level
ones included), the subclasses of the value-iteration learner, the functions that build result.json's
fields (a dict literal with the keys "status", "K" and "history"), the places that decide a final
status (calls of ``resolve``), the largest module and the largest function (lines).
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(tree: ast.AST, name: str, is_package: bool, modules: set[str]) -> set[str]:
    """The package modules ``name`` imports (relative imports resolved; function-level ones too):
    ``from X import n`` is an edge to the module ``X.n`` where that is a module, else to ``X``
    (a module, or a package's ``__init__``, which must have run far enough to hold ``n``)."""
    out = set()
    package = name if is_package else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package
            for _ in range(node.level - 1):
                base = base.rpartition(".")[0]
            target = node.module or ""
            target = f"{base}.{target}".strip(".") if node.level else target
            for a in node.names:
                out.add(f"{target}.{a.name}" if f"{target}.{a.name}" in modules else target)
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]
    sys.setrecursionlimit(10000)

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def counts(root: Path) -> dict:
    files = sorted(root.rglob("*.py"))
    trees = {module_name(f, root): (f, ast.parse(f.read_text(encoding="utf-8"))) for f in files}
    names = set(trees)
    graph = {name: {d for d in imports(tree, name, path.name == "__init__.py", names) if d in names and d != name}
             for name, (path, tree) in trees.items()}
    subclasses, builders, deciders, functions = [], [], [], []
    family = {"MultistepQLearner"}
    changed = True
    while changed:                    # subclasses of subclasses too
        changed = False
        for name, (_, tree) in trees.items():
            for node in ast.walk(tree):
                if isinstance(node, ast.ClassDef) and node.name not in family:
                    bases = {b.id if isinstance(b, ast.Name) else getattr(b, "attr", "") for b in node.bases}
                    if bases & family:
                        family.add(node.name)
                        subclasses.append(f"{name}.{node.name}")
                        changed = True
    for name, (path, tree) in trees.items():
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                functions.append((node.end_lineno - node.lineno + 1, f"{name}.{node.name}"))
                for sub in ast.walk(node):
                    if isinstance(sub, ast.Dict):
                        keys = {k.value for k in sub.keys if isinstance(k, ast.Constant)}
                        if {"status", "K", "history"} <= keys:
                            builders.append(f"{name}.{node.name}")
            if isinstance(node, ast.Call):       # status.resolve(...), or resolve imported from it
                f = node.func
                if (isinstance(f, ast.Name) and f.id == "resolve") or (
                        isinstance(f, ast.Attribute) and f.attr == "resolve" and isinstance(f.value, ast.Name)
                        and f.value.id in ("status", "Status")):
                    deciders.append(f"{name}:{node.lineno}")
    sizes = sorted((len(p.read_text(encoding="utf-8").splitlines()), n) for n, (p, _) in trees.items())
    return {"modules": len(trees), "import_cycles": cycles(graph), "vi_subclasses": sorted(subclasses),
            "result_builders": sorted(set(builders)), "status_resolves": deciders,
            "largest_module": sizes[-1], "largest_function": max(functions)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, default=ROOT / "torch_msql")
    args = ap.parse_args()
    c = counts(args.root)
    print(f"modules                                {c['modules']}")
    print(f"import cycles                          {len(c['import_cycles'])}"
          + "".join(f"\n    {' <-> '.join(cyc)}" for cyc in c["import_cycles"]))
    print(f"subclasses of MultistepQLearner        {len(c['vi_subclasses'])}: {', '.join(c['vi_subclasses'])}")
    print(f"builders of result.json's fields       {len(c['result_builders'])}: {', '.join(c['result_builders'])}")
    print(f"calls of Status resolve                {len(c['status_resolves'])}: {', '.join(c['status_resolves'])}")
    print(f"largest module                         {c['largest_module'][1]} ({c['largest_module'][0]} lines)")
    print(f"largest function                       {c['largest_function'][1]} ({c['largest_function'][0]} lines)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
