"""TensorBoard scalars of a run, grouped by phase: convergence/, error/, cost/, data/, schedule/, eval/.

One writer per run folder (``train``, ``fit`` and each shard's piece); off when
``logging.tensorboard`` is false. ``error/K_*`` are absolute (max|K - K*|), ``error/K_rel_*``
relative to max|K*|, as the summary gives them.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from ..formatting import json_floats as _floats, yaml_text
from ..learning.base import max_abs
from .result import relative_errors

__all__ = ["ScalarLogger"]


class ScalarLogger:
    """TensorBoard scalars grouped by phase (convergence/, error/, cost/, data/, schedule/, eval/)."""

    def __init__(self, run_dir: Path, enabled: bool, config: dict, learner, truth=None):
        self.writer = None
        self.has_kernel, self.schedule_tag = learner.has_kernel, learner.schedule_tag
        # max|K*| per episode, for error/K_rel (the summary's max|K - K*| / max|K*|); None: no truth
        self.K_scale = None if truth is None else _floats(max_abs(truth.K))
        if enabled:
            # imported here: TensorBoard's protobufs are 0.13 s of start-up (python -X importtime)
            from torch.utils.tensorboard import SummaryWriter
            self.writer = SummaryWriter(log_dir=str(run_dir))
            self.writer.add_text("config", "```yaml\n" + yaml_text(config) + "\n```")

    def iteration(self, j: int, record: dict):
        if self.writer is None:
            return
        w = self.writer
        pairs = (("dH", "convergence/dH"), ("H_error", "error/H")) if self.has_kernel else ()
        for key, tag in (*pairs, ("K_error", "error/K")):
            if record[key] is None:            # no truth (a plant without a model)
                continue
            values = torch.tensor([v for v in record[key] if v is not None] or [math.nan])
            w.add_scalar(f"{tag}_max", values.max().item(), j)
            w.add_scalar(f"{tag}_median", values.median().item(), j)
        rel = relative_errors(record["K_error"], self.K_scale)
        if rel is not None:              # error/K_* are absolute, max|K - K*|; these relative to max|K*|
            values = torch.tensor([v for v in rel if v is not None] or [math.nan])
            w.add_scalar("error/K_rel_max", values.max().item(), j)
            w.add_scalar("error/K_rel_median", values.median().item(), j)
        if record.get("excess_cost") is not None:     # null: infinite cost
            excess = torch.tensor([math.inf if v is None else v for v in record["excess_cost"]])
            w.add_scalar("cost/excess_max", excess.max().item(), j)
            w.add_scalar("cost/excess_median", excess.median().item(), j)
            w.add_scalar("cost/stable_fraction", sum(record["closed_loop_stable"]) / len(excess), j)
        w.add_scalar(self.schedule_tag, record["N_j"], j)
        if "phase" in record:     # hybrid: fraction of the active episodes that took a PI step
            taken = [p == "policy_iteration" for p in record["phase"] if p is not None]
            w.add_scalar("schedule/phase", sum(taken) / max(len(taken), 1), j)
        w.add_scalar("data/rank_min", min(record["rank"]), j)
        conds = [c for c in record["cond"] if c is not None and c > 0]   # 0: a solve of NaN rows
        w.add_scalar("data/log10_cond_max", math.log10(max(conds)) if conds else math.inf, j)

    def close(self, result: dict | None):
        """Flush and close; ``result``: its eval/ scalars first (None: none, the run is discarded)."""
        if self.writer is None:
            return
        if result is None:
            self.writer.close()
            return
        for key in ("tracking_rms", "tracking_rms_star") if result.get("evaluation") else ():
            values = [v for v in result["evaluation"][key] or [] if v is not None]
            if values:
                self.writer.add_scalar(f"eval/{key}_max", max(values), 0)
        if result.get("excess_cost") is not None:
            excess = [math.inf if v is None else v for v in result["excess_cost"]]
            self.writer.add_scalar("eval/excess_cost_max", max(excess), 0)
        for key in ("ratio", "ratio_star") if result.get("tracking") else ():
            values = [math.inf if v is None else v for v in result["tracking"][key] or []]
            if values:
                self.writer.add_scalar(f"eval/tracking_{key}_max", max(values), 0)
        self.writer.flush()
        self.writer.close()
