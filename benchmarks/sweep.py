"""One whole-process sweep, as a worker the benchmarks start in a fresh subprocess.

    python benchmarks/sweep.py --episodes 1024 [--gamma 0.5] [--set KEY=VALUE ...]

The paper's inverter with Ro spread over 40..60 ohm (configs/ro_sweep.yaml with ``episodes``
values of Ro and the given gamma), run end to end by ``run_experiment`` into a temporary folder
without TensorBoard. Prints one JSON line: ``cpu_s`` and ``wall_s`` of the whole process (from
its start, imports included), ``import_torch_s`` and ``import_package_s`` (CPU), ``run_s`` (CPU
time of ``run_experiment``) and within it ``evaluation_s`` and ``ground_truth_s``, the
iterations, the statuses and the size of the last ``checkpoint.pt``. It imports whichever
``torch_msql`` is first on ``PYTHONPATH``, so the same worker measures an earlier revision.
"""

from __future__ import annotations

import time

_WALL0 = time.perf_counter()
_CPU0 = time.process_time()

import argparse  # noqa: E402
import collections  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "ro_sweep.yaml"


def run_sweep_subprocess(episodes: int, *, gamma: float = 0.5, extra=(), env=None,
                         pythonpath: str | None = None) -> dict:
    """Run this worker in a fresh Python (``pythonpath``: the revision to import; default: this
    one) and return its JSON line as a dict."""
    env = dict(os.environ if env is None else env)
    env["PYTHONPATH"] = pythonpath or str(Path(__file__).resolve().parent.parent)
    cmd = [sys.executable, __file__, "--episodes", str(episodes), "--gamma", str(gamma)]
    for item in extra:
        cmd += ["--set", item]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"sweep worker failed ({out.returncode}): {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _timed(fn, spent: dict, what: str):
    def wrapper(*args, **kwargs):
        start = time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            spent[what] += time.process_time() - start
    return wrapper


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, required=True)
    ap.add_argument("--gamma", type=float, default=0.5)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    import torch
    t_torch = time.process_time() - _CPU0
    from torch_msql.run import experiment
    from torch_msql.run.config import apply_overrides, load_config
    t_pkg = time.process_time() - _CPU0 - t_torch
    spent = collections.defaultdict(float)
    # the evaluation (evaluation_rms here; the rollouts in earlier revisions) and the ground truth
    for name, what in (("evaluation_rms", "evaluation"), ("rollout", "evaluation"),
                       ("build_ground_truth", "ground_truth")):
        if hasattr(experiment, name):
            setattr(experiment, name, _timed(getattr(experiment, name), spent, what))
    config = load_config(CONFIG)
    config["plant"]["Ro"] = torch.linspace(40.0, 60.0, args.episodes).tolist() if args.episodes > 1 else [50.0]
    config["cost"]["gamma"] = args.gamma
    config["logging"]["tensorboard"] = False
    config = apply_overrides(config, args.overrides) if args.overrides else config
    with tempfile.TemporaryDirectory() as root:
        c0 = time.process_time()
        result = experiment.run_experiment(config, Path(root) / "run", echo=False)
        run_s = time.process_time() - c0
        checkpoint_bytes = (Path(root) / "run" / "checkpoint.pt").stat().st_size
    print(json.dumps({
        "episodes": args.episodes, "cpu_s": time.process_time() - _CPU0,
        "wall_s": time.perf_counter() - _WALL0, "import_torch_s": t_torch, "import_package_s": t_pkg,
        "run_s": run_s, "evaluation_s": spent["evaluation"], "ground_truth_s": spent["ground_truth"],
        "checkpoint_bytes": checkpoint_bytes,
        "iteration": result["iteration"], "iterations": result["iterations"],
        "K": result["K"],
        "statuses": dict(collections.Counter(result["status"])),
        "threads": torch.get_num_threads(),
    }))


if __name__ == "__main__":
    main()
