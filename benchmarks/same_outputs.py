"""Check that two revisions write the same numbers: result.json, history.jsonl, checkpoint.pt and
the TensorBoard scalars of the same configs, each run in a fresh process of each revision.

    python benchmarks/same_outputs.py --base /path/to/other/checkout [--cases ro_sweep noise ...]

Every field of result.json but the timings must be equal, history.jsonl equal byte for byte,
every tensor of checkpoint.pt equal (bits, NaN included) but the learning time and the config's
fingerprint, config.yaml equal in every key both have (a key new in one revision is named), and
every scalar TensorBoard logged equal. Prints one line per case and exits 1 on any difference.

``--cond-rtol R``: where one revision estimates the condition number and the other computes it
(issue 21: cond bracketed from one QR), the per-iteration cond of the history and TensorBoard's
data/log10_cond_max are left out, and an episode's last cond (status_detail; the checkpoint's
monitor, with what is made of it: K's resolution, the stopping rule's tol) must agree within R
relative (or, for an episode held since an earlier record, whose cond is reported with its
bounds, lie within them); everything else (H, K, dH, statuses, messages) as above.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TIMING_FIELDS = ("learn_time_s", "wall_time_s")

# name -> (config, overrides, episodes of Ro over 40..60 or None: as the config has them)
CASES = {
    "ro_sweep": ("configs/ro_sweep.yaml", [], None),
    "noise": ("configs/ro_sweep.yaml", ["noise.measurement=1e-6"], None),
    "sweep256": ("configs/ro_sweep.yaml", ["cost.gamma=0.5"], 256),
    "hybrid": ("configs/hybrid_unstable.yaml", [], None),
    "mimo": ("configs/mimo.yaml", [], None),
    "unstable": ("configs/unstable.yaml", [], None),
    "identify": ("configs/paper_identify.yaml", [], None),
    "policy_iteration": ("configs/paper_policy_iteration.yaml", [], None),
    "bursts": ("configs/bursts.yaml", [], None),
    "bptt": ("configs/bptt.yaml", [], None),
    "very_noisy": ("configs/ro_sweep.yaml", ["noise.measurement=0.05", "learner.max_iterations=8"], None),
    "unstable_gains": ("configs/ro_sweep.yaml", ["noise.measurement=10.0", "learner.max_iterations=6"], None),
    # one-step value iteration (with --this-set learner.reuse=none against a revision before it)
    "one_step": ("configs/ro_sweep.yaml", ["learner.beta=0", "learner.max_iterations=12"], None),
    "one_step_noise": ("configs/paper_gamma09.yaml", ["learner.beta=0", "noise.measurement=[0.001,0.001]",
                                                      "learner.samples=200", "learner.max_iterations=6"], None),
}
# and every other shipped config as it is
CASES.update({path.stem: (f"configs/{path.name}", [], None) for path in sorted((ROOT / "configs").glob("*.yaml"))
              if not any(case[0] == f"configs/{path.name}" and not case[1] and case[2] is None
                         for case in CASES.values())})

WORKER = """
import sys, torch
from pathlib import Path
from torch_msql.run.config import apply_overrides, load_config
from torch_msql.run.experiment import run_experiment
config = load_config(Path(sys.argv[1]))
episodes = int(sys.argv[3])
if episodes:
    config["plant"]["Ro"] = torch.linspace(40.0, 60.0, episodes).tolist()
config["logging"]["tensorboard"] = True
config = apply_overrides(config, sys.argv[4:]) if sys.argv[4:] else config
run_experiment(config, Path(sys.argv[2]), echo=False)
"""


def run(revision: Path, case: tuple, out: Path, extra: list[str] = ()) -> None:
    config, overrides, episodes = case
    overrides = [*overrides, *extra]
    env = {**os.environ, "PYTHONPATH": str(revision), "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-c", WORKER, str(ROOT / config), str(out), str(episodes or 0), *overrides],
                   env=env, check=True, cwd=revision)


# --cond-rtol: None (cond equal like every number) or the relative agreement asked of a last cond
COND_RTOL: float | None = None


def _close(a, b, rtol: float) -> bool:
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y, rtol) for x, y in zip(a, b))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return a == b or (math.isnan(a) and math.isnan(b)) or abs(a - b) <= rtol * max(abs(a), abs(b))
    return a == b


def without_cond(node):
    """``node`` (a history record or a list of them) less its per-iteration ``cond`` (and the
    bounds that stand beside an estimated one)."""
    if isinstance(node, list):
        return [without_cond(x) for x in node]
    return {k: v for k, v in node.items() if k not in ("cond", "cond_bounds")} if isinstance(node, dict) else node


def _same_cond(a: dict, b: dict) -> bool:
    """An episode's last cond within COND_RTOL, or where one revision reports it only bracketed
    (``cond_bounds``, an episode held since an earlier record), the other's inside the bracket."""
    for x, y in ((a, b), (b, a)):
        if "cond_bounds" in y and "cond_bounds" not in x:
            lo, hi = y["cond_bounds"]
            return x["cond"] is not None and lo * (1 - COND_RTOL) <= x["cond"] <= hi * (1 + COND_RTOL)
    return _close(a["cond"], b["cond"], COND_RTOL)


def same_json(a, b) -> bool:
    """Equal, NaN equal to NaN (a ``cond`` within COND_RTOL where it is set)."""
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, dict) and isinstance(b, dict):
        if COND_RTOL is not None and "cond" in a and "cond" in b:
            return _same_cond(a, b) and same_json(without_cond(a), without_cond(b))
        return a.keys() == b.keys() and all(same_json(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same_json(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def same_tensors(a, b) -> bool:
    import torch
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        if a.shape != b.shape or a.dtype != b.dtype:
            return False
        if a.is_floating_point():
            return bool(((a == b) | (torch.isnan(a) & torch.isnan(b))).all())
        return torch.equal(a, b)
    if isinstance(a, dict) and isinstance(b, dict):
        if COND_RTOL is not None and isinstance(a.get("cond"), torch.Tensor):
            # the monitor's last cond, and what is made of it: K's resolution, the tol max(learner.tol,
            # eps cond); where one revision kept only bounds (cond_lo, cond_hi: an episode held since
            # an earlier record) the other's cond within them, and those of its K's resolution
            bounds = next(((x, y) for x, y in ((a, b), (b, a)) if "cond_lo" in y and "cond_lo" not in x), None)
            held = torch.zeros_like(a["cond"], dtype=torch.bool)
            if bounds is not None:
                x, y = bounds
                held = torch.isfinite(y["cond_lo"])
                lo, hi = y["cond_lo"] * (1 - COND_RTOL), y["cond_hi"] * (1 + COND_RTOL)
                if not bool(((x["cond"] >= lo) & (x["cond"] <= hi))[held].all()):
                    return False
            loose = [k for k in ("cond", "gain_res", "tol") if k in a and k in b]
            close = all(a[k].shape == b[k].shape and bool((torch.isclose(a[k], b[k], rtol=COND_RTOL, atol=0.0,
                                                                          equal_nan=True) | held).all())
                        for k in loose)
            rest = lambda d: {k: v for k, v in d.items() if k not in (*loose, "cond_lo", "cond_hi")}  # noqa: E731
            return close and same_tensors(rest(a), rest(b))
        return a.keys() == b.keys() and all(same_tensors(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same_tensors(x, y) for x, y in zip(a, b))
    return same_json(a, b)


def scalars(run_dir: Path) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    # lists, not tuples: same_json compares NaN equal inside lists (a tuple's == does not)
    return {tag: [[e.step, e.value] for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _flat(node, prefix=""):
    if isinstance(node, dict):
        out = {}
        for k, v in node.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: node}


def _config_keys(a: Path, b: Path) -> list[str] | None:
    """The keys that only one of two config.yaml files has, or None where a shared key differs."""
    import yaml
    fa, fb = (_flat(yaml.safe_load(p.read_text())) for p in (a, b))
    if any(not same_json(fa[k], fb[k]) for k in fa.keys() & fb.keys()):
        return None
    return sorted(fa.keys() ^ fb.keys())


def new_keys(a: Path, b: Path) -> list[str]:
    return _config_keys(a / "config.yaml", b / "config.yaml") or []


def compare(a: Path, b: Path) -> list[str]:
    import torch
    bad = []
    ra, rb = (json.loads((d / "result.json").read_text()) for d in (a, b))
    if COND_RTOL is not None:
        ra["history"], rb["history"] = without_cond(ra.get("history")), without_cond(rb.get("history"))
    for key in sorted(set(ra) | set(rb)):
        if key not in TIMING_FIELDS and not same_json(ra.get(key), rb.get(key)):
            bad.append(f"result.json {key}")
    if COND_RTOL is None:
        if (a / "history.jsonl").read_bytes() != (b / "history.jsonl").read_bytes():
            bad.append("history.jsonl")
    else:
        lines = [[without_cond(json.loads(x)) for x in (d / "history.jsonl").read_text().splitlines()] for d in (a, b)]
        if not same_json(*lines):
            bad.append("history.jsonl")
    ca, cb = (torch.load(d / "checkpoint.pt", weights_only=True) for d in (a, b))
    # the fingerprint of the resolved config changes with every new config key; config.yaml is
    # compared instead (keys only one revision has are reported, not counted as a difference)
    ca = {k: v for k, v in ca.items() if k not in ("elapsed", "config_sha256")}
    cb = {k: v for k, v in cb.items() if k not in ("elapsed", "config_sha256")}
    if not same_tensors(ca, cb):
        bad.append("checkpoint.pt")
    new = _config_keys(a / "config.yaml", b / "config.yaml")
    if new is None:
        bad.append("config.yaml")
    sa, sb = scalars(a), scalars(b)
    if COND_RTOL is not None:
        for tags in (sa, sb):
            tags.pop("data/log10_cond_max", None)
    if not same_json(sa, sb):
        bad.append("tensorboard scalars")
    return bad


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", type=Path, required=True, help="checkout of the revision to compare with")
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--this-set", dest="this_set", metavar="KEY=VALUE", action="append", default=[],
                    help="an override for this revision only (a key the other revision does not have, "
                    "set to what it did: --this-set learner.reuse=none)")
    ap.add_argument("--cond-rtol", type=float, default=None,
                    help="per-iteration cond left out, an episode's last cond within this relative (above)")
    args = ap.parse_args()
    global COND_RTOL
    COND_RTOL = args.cond_rtol
    failed = False
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.cases:
            a, b = Path(tmp) / f"{name}-base", Path(tmp) / f"{name}-this"
            run(args.base.resolve(), CASES[name], a)
            run(ROOT, CASES[name], b, args.this_set)
            bad = compare(a, b)
            failed |= bool(bad)
            added = new_keys(a, b) if not bad else []
            note = f" (config keys of one revision only: {', '.join(added)})" if added else ""
            print(f"{name}: {'same' + note if not bad else 'DIFFERENT: ' + ', '.join(bad)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
