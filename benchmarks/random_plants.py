"""The random-plant suite's table: plants by class, share with K within 1e-6 of K*, worst K
error, statuses (tests/learning/plant_suite.py has the generator and the truth).

    python benchmarks/random_plants.py [--count 48] [--seed 2026] [--previous [COMMIT]] [--float32]

``--previous`` runs the same suite against an earlier commit of the package (default 2c0768d,
before the rank cut-off from precision and the stopping rule on the determined part: rank_rtol
1e-10, dH on all of H), exported with ``git archive`` into a temporary folder; ``--float32``
runs it in float32. Run from the repository root with OMP_NUM_THREADS=1.
"""

from __future__ import annotations

import argparse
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=48)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--previous", nargs="?", const=PREVIOUS, default=None)
    ap.add_argument("--float32", action="store_true")
    args = ap.parse_args(argv)
    if args.previous:               # the same script, with the old package first on the path
        with tempfile.TemporaryDirectory() as tmp:
            archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.previous, "torch_msql"],
                                     check=True, capture_output=True).stdout
            subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
            env = {**os.environ, "PYTHONPATH": tmp, "RANDOM_PLANTS_CODE": args.previous}
            cmd = [sys.executable, __file__, "--count", str(args.count), "--seed", str(args.seed)]
            return subprocess.run(cmd + (["--float32"] if args.float32 else []), env=env).returncode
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
    code = os.environ.get("RANDOM_PLANTS_CODE", "this tree")
    print(f"random-plant suite: {args.count} plants, seed {args.seed}, {dtype}, package "
          f"{code} ({Path(torch_msql.__file__).parent}), {time.perf_counter() - start:.0f} s\n")
    print(table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
