"""The random-plant suite's table: plants by class, share with K within 1e-6 of K*, worst K
error, statuses (tests/learning/plant_suite.py has the generator and the truth).

    python benchmarks/random_plants.py [--count 48] [--seed 2026] [--previous [COMMIT]] [--float32]
        [--compare COMMIT]

``--previous`` runs the same suite against an earlier commit of the package (default 2c0768d,
before the rank cut-off from precision and the stopping rule on the determined part: rank_rtol
1e-10, dH on all of H), exported with ``git archive`` into a temporary folder; ``--float32``
runs it in float32. ``--compare COMMIT`` runs the suite with this tree and with that commit and
prints, plant by plant, whether status and iterations are equal and how far the two K lie apart
(relative to max|K|, against eps cond of the plant's last solve). Run from the repository root
with OMP_NUM_THREADS=1.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PREVIOUS = "2c0768d"


def table(results: list[dict]) -> str:
    groups = defaultdict(list)
    for r in sorted(results, key=lambda r: (r["case"].unstable, r["case"].n)):
        c = r["case"]
        groups[(0, f"n {c.n}", "unstable" if c.unstable else "stable")].append(r)
        groups[(1, "reference", c.reference)].append(r)
        groups[(2, "hard from K = 0" if c.hard_from_zero_gain else "the rest", "")].append(r)
    groups[(3, "all", "")] = results
    lines = ["| class | | plants | K within 1e-6 | worst K error | statuses |", "|---|---|---:|---:|---:|---|"]
    for (_, a, b), rs in sorted(groups.items(), key=lambda kv: kv[0][0]):
        good = sum(r["K_error"] <= 1e-6 for r in rs)
        worst = max(r["K_error"] for r in rs)
        st = ", ".join(f"{k} {v}" for k, v in sorted(Counter(r["status"] for r in rs).items()))
        lines.append(f"| {a} | {b} | {len(rs)} | {100 * good / len(rs):.0f}% | {worst:.1e} | {st} |")
    bad_ok = [r for r in results if r["status"] == "ok" and not r["K_error"] <= 1e-4]
    lines.append(f"\nok with K worse than 1e-4: {len(bad_ok)}")
    for r in results:
        if not r["K_error"] <= 1e-6 or r["status"] != "ok":
            lines.append(f"- {r['case'].label} (open-loop growth {r['case'].first_growth:.1e}): {r['status']}, "
                         f"K error {r['K_error']:.1e}: {r['message'][:240]}")
    return "\n".join(lines)


def run_at(commit: str, args, tmp: str, extra=()) -> subprocess.CompletedProcess:
    """This script on the package of ``commit`` (``git archive`` into ``tmp``)."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", commit, "torch_msql"],
                             check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
    env = {**os.environ, "PYTHONPATH": tmp, "RANDOM_PLANTS_CODE": commit}
    cmd = [sys.executable, __file__, "--count", str(args.count), "--seed", str(args.seed), *extra]
    return subprocess.run(cmd + (["--float32"] if args.float32 else []), env=env, capture_output=bool(extra))


def compare(args) -> int:
    """Plant by plant, this tree against ``args.compare``; exits 1 where a status or an iteration
    count differs."""
    with tempfile.TemporaryDirectory() as tmp:
        paths = [Path(tmp) / "this.json", Path(tmp) / "other.json"]
        subprocess.run([sys.executable, __file__, "--count", str(args.count), "--seed", str(args.seed),
                        "--json", str(paths[0]), *(["--float32"] if args.float32 else [])], check=True,
                       capture_output=True)
        (Path(tmp) / "pkg").mkdir()
        run_at(args.compare, args, str(Path(tmp) / "pkg"), ["--json", str(paths[1])]).check_returncode()
        this, other = (json.loads(p.read_text()) for p in paths)
    same_status = sum(a["status"] == b["status"] for a, b in zip(this, other))
    same_iter = sum(a["iterations"] == b["iterations"] for a, b in zip(this, other))
    gaps = [max(abs(x - y) for x, y in zip(a["K"], b["K"])) / max(max(map(abs, b["K"])), 1e-300)
            for a, b in zip(this, other)]
    ratio = [g / (2.2e-16 * b["cond"]) if b["cond"] else math.inf for g, b in zip(gaps, other)]
    print(f"random-plant suite, {len(this)} plants: this tree against {args.compare}\n"
          f"  status equal {same_status}/{len(this)}, iterations equal {same_iter}/{len(this)}\n"
          f"  K apart (max|dK| / max|K|): at most {max(gaps):.2g}, at most {max(ratio):.3g} eps cond of the "
          f"plant's last solve; bit for bit on {sum(g == 0 for g in gaps)}")
    for a, b in zip(this, other):
        if a["status"] != b["status"] or a["iterations"] != b["iterations"]:
            print(f"  differs: {a['name']}: {b['status']} in {b['iterations']} -> {a['status']} in {a['iterations']}")
    return 0 if same_status == same_iter == len(this) else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=48)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--previous", nargs="?", const=PREVIOUS, default=None)
    ap.add_argument("--float32", action="store_true")
    ap.add_argument("--compare", default=None, metavar="COMMIT")
    ap.add_argument("--json", default=None, help=argparse.SUPPRESS)     # per-plant results, for --compare
    args = ap.parse_args(argv)
    if args.compare:
        return compare(args)
    if args.previous:               # the same script, with the old package first on the path
        with tempfile.TemporaryDirectory() as tmp:
            return run_at(args.previous, args, tmp).returncode
    sys.path.insert(0, str(ROOT / "tests" / "learning"))
    import torch
    from plant_suite import make_cases, run_case

    import torch_msql
    torch.set_num_threads(1)
    dtype = torch.float32 if args.float32 else torch.float64
    start = time.perf_counter()
    results = []
    for case in make_cases(args.count, args.seed):
        try:
            results.append(run_case(case, dtype=dtype))
        except Exception as exc:     # a crash is a result too (the old code raised on some)
            results.append({"case": case, "status": f"raised {type(exc).__name__}", "message": str(exc),
                            "iterations": 0, "K_error": math.inf, "undetermined": []})
    if args.json:
        name = lambda c: (f"n {c.n} m {c.m} p {c.p} {'unstable' if c.unstable else 'stable'} "  # noqa: E731
                          f"{c.reference} gamma {c.gamma}")
        Path(args.json).write_text(json.dumps([{"name": f"{i}: {name(r['case'])}", "status": r["status"],
                                                "iterations": r["iterations"], "K": r.get("K", []),
                                                "cond": r.get("cond")} for i, r in enumerate(results)]))
        return 0
    code = os.environ.get("RANDOM_PLANTS_CODE", "this tree")
    print(f"random-plant suite: {args.count} plants, seed {args.seed}, {dtype}, package "
          f"{code} ({Path(torch_msql.__file__).parent}), {time.perf_counter() - start:.0f} s\n")
    print(table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
