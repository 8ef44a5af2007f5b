"""Sweeps across processes and machines (Lightning Fabric), and sweeps in chunks.

    torch-msql train --config configs/ro_sweep.yaml --devices 2            two processes (gloo)
    torch-msql train --config big.yaml --chunk-size 4096                    4,096 episodes at a time
    torch-msql train --config big.yaml --devices 4 --num-nodes 2 --run-dir /shared/run   8 processes
    torch-msql resume RUN_DIR                                               the same layout again

The sweep's episodes are cut into ``world_size`` contiguous shards (boundaries at multiples of
:data:`ALIGN` episodes), and each shard into chunks of ``--chunk-size`` episodes. Every piece is
an ordinary run folder, ``RUN_DIR/shards/rank_K`` (or ``.../rank_K/chunk_J``) run by
:func:`~.experiment.run_experiment` on those episodes alone: it checkpoints and resumes on its
own, and since the random draws are keyed by the global episode index
(:mod:`torch_msql.system.draws`) an episode learns on the same numbers in any piece. Global
rank 0 then merges:

* without ``--chunk-size``: ``result.json`` as a single run writes it (per-episode lists
  concatenated in global order, the history per iteration), plus ``shards`` (the layout); the
  merged TensorBoard scalars go to ``RUN_DIR`` beside each piece's own;
* with ``--chunk-size``: the per-episode scalars (status, errors, iterations, the sweep's
  per-episode config values, ...) stream into ``episodes.parquet`` one row group per chunk, the
  per-episode arrays (H, K, H*, K*) stream into ``arrays.npz``, and ``result.json`` is the
  summary.

Layout and pieces are fixed when the run starts (``sharding.json``), so ``resume`` goes on with
the same ones: finished pieces are kept, interrupted ones resume from their checkpoint.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
import zipfile
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from ..errors import ConfigError, MsqlInputError
from ..formatting import yaml_text
from .build import build_problem, initial_guess
from .checkpoint import CHECKPOINT
from .episodes import check_cuttable, split_range
from .exits import INTERRUPTS, Interrupted, signal_name
from .experiment import RunInterrupted, run_experiment
from .result import EPISODE_FIELDS, merge_result_fields
from .scalars import ScalarLogger
from .rundir import atomic_write_json, atomic_write_text, claim_run_dir, new_run_dir
from .summary import format_summary

__all__ = ["ALIGN", "LAYOUT", "ScaleOut", "add_scale_out_options", "scale_out_from_args", "run_sharded",
           "is_sharded", "resume_sharded", "pieces"]

LAYOUT = "sharding.json"
# Pieces start at multiples of ALIGN episodes, so that every per-episode row keeps its offset
# modulo 64 bytes in every batched tensor: MKL may round differently at other alignments.
ALIGN = 8
ARRAYS = ("H", "K", "H_star", "K_star")
PARQUET_HINT = 'pip install -e ".[parquet]"'


@dataclass(frozen=True)
class ScaleOut:
    """``devices`` processes per node on ``num_nodes`` nodes (Fabric's ``accelerator`` and
    ``strategy``); ``chunk_size``: episodes per piece within a process (None: one piece)."""

    devices: int = 1
    num_nodes: int = 1
    accelerator: str = "cpu"
    strategy: str = "ddp"
    chunk_size: int | None = None

    @property
    def world_size(self) -> int:
        return self.devices * self.num_nodes

    @property
    def active(self) -> bool:
        return self.world_size > 1 or self.chunk_size is not None


def add_scale_out_options(p) -> None:
    """``--devices``, ``--num-nodes``, ``--accelerator``, ``--strategy``, ``--chunk-size``."""
    g = p.add_argument_group("scale-out (torch_msql.run.sharded)")
    g.add_argument("--devices", type=int, default=1, metavar="N",
                   help="processes per node, each learning a contiguous shard of the episodes (Lightning Fabric)")
    g.add_argument("--num-nodes", type=int, default=1, metavar="N",
                   help="machines (launch the same command on each, with MASTER_ADDR, MASTER_PORT and "
                   "NODE_RANK set, and a --run-dir they share)")
    g.add_argument("--accelerator", default=None, choices=("cpu", "cuda", "gpu", "auto"),
                   help="Fabric accelerator (default: from the config's device); cpu uses gloo, cuda NCCL")
    g.add_argument("--strategy", default="ddp", help="Fabric strategy (default ddp: one process per device)")
    g.add_argument("--chunk-size", type=int, default=None, metavar="C",
                   help=f"learn C episodes at a time (rounded up to a multiple of {ALIGN}); per-episode "
                   "scalars go to episodes.parquet, the arrays to arrays.npz, result.json is the summary")


def scale_out_from_args(args, config: dict | None) -> ScaleOut:
    """The checked scale-out options (the accelerator follows the config's device by default)."""
    for name in ("devices", "num_nodes"):
        if getattr(args, name) < 1:
            raise ConfigError(f"--{name.replace('_', '-')}: {getattr(args, name)} is not a positive count")
    chunk = args.chunk_size
    if chunk is not None:
        if chunk < 1:
            raise ConfigError(f"--chunk-size: {chunk} is not a positive number of episodes")
        chunk = -(-chunk // ALIGN) * ALIGN
    accelerator = args.accelerator
    if accelerator is None:
        device = str((config or {}).get("device", "cpu"))
        accelerator = "cpu" if device.startswith("cpu") else "cuda" if device.startswith("cuda") else "auto"
    return ScaleOut(args.devices, args.num_nodes, accelerator, args.strategy, chunk)


# -- the pieces -------------------------------------------------------------------------------
def pieces(total: int, scale: ScaleOut, rank: int) -> list[tuple[int, int, str]]:
    """Rank ``rank``'s pieces: ``(start, stop, folder relative to the run)`` in global order."""
    blocks = -(-total // ALIGN)
    start, stop = (min(total, ALIGN * b) for b in split_range(0, blocks, scale.world_size)[rank])
    if start >= stop:
        return []
    folder = f"shards/rank_{rank}"
    if scale.chunk_size is None:
        return [(start, stop, folder)]
    return [(a, min(a + scale.chunk_size, stop), f"{folder}/chunk_{j}")
            for j, a in enumerate(range(start, stop, scale.chunk_size))]


def _run_piece(config: dict, run_dir: Path, start: int, stop: int, folder: str) -> None:
    """One piece: skipped when complete, resumed from its checkpoint, or started."""
    path = run_dir / folder
    state = _run_state(path)
    if state == "completed":
        return
    resume = (path / CHECKPOINT).is_file()
    run_experiment(config, path, echo=False, resume=resume, episodes=(start, stop))


def _run_state(path: Path) -> str | None:
    try:
        return json.loads((path / "result.json").read_text()).get("run_state")
    except (OSError, ValueError):
        return None


# -- the processes ----------------------------------------------------------------------------
class _Group:
    """The processes of the run: Fabric's when there are several, else this one alone."""

    def __init__(self, scale: ScaleOut):
        self.fabric = None
        self.rank, self.size = 0, 1
        if scale.world_size > 1:
            if not _command_line():
                raise ConfigError("--devices/--num-nodes above 1 need the command line (torch-msql train or "
                                  "python -m torch_msql.train): Fabric starts the other processes by running it again")
            from lightning.fabric import Fabric      # loads slowly: only for a multi-process run

            # each process's CUDA device is its current one (Fabric sets it), so the config's
            # device "cuda" puts every shard on its own GPU
            self.fabric = Fabric(accelerator=scale.accelerator, strategy=scale.strategy,
                                 devices=scale.devices, num_nodes=scale.num_nodes)
            self.fabric.launch()        # re-runs this command line for the other local ranks
            self.rank, self.size = self.fabric.global_rank, self.fabric.world_size

    def broadcast(self, obj):
        return obj if self.fabric is None else self.fabric.broadcast(obj, src=0)

    def gather(self, obj) -> list:
        if self.fabric is None:
            return [obj]
        out = [None] * self.size
        torch.distributed.all_gather_object(out, obj)
        return out

    def barrier(self) -> None:
        if self.fabric is not None:
            self.fabric.barrier()


def _command_line() -> bool:
    """Started as ``torch-msql ...`` or ``python -m torch_msql...`` (what Fabric can run again)."""
    import __main__
    spec = getattr(__main__, "__spec__", None)
    return (spec is not None and spec.name.startswith("torch_msql")) or \
        os.path.basename(sys.argv[0] if sys.argv else "").startswith("torch-msql")


def _failure(exc: BaseException) -> dict:
    """What a rank reports about how its pieces ended."""
    if isinstance(exc, (Interrupted, *INTERRUPTS)):
        name = exc.signal_name if isinstance(exc, Interrupted) else signal_name(exc)
        return {"kind": "interrupted", "signal": name, "message": str(exc)}
    return {"kind": "error", "type": type(exc).__name__, "message": str(exc), "input": isinstance(exc, MsqlInputError)}


def _open(config: dict, run_dir, root, scale: ScaleOut, total: int) -> Path:
    """The new run folder with config.yaml and the layout (on global rank 0)."""
    path = claim_run_dir(run_dir) if run_dir is not None else new_run_dir(config["name"], root)
    atomic_write_text(path / "config.yaml", yaml_text(config))
    atomic_write_json(path / LAYOUT, {"episodes": total, "align": ALIGN, **asdict(scale)})
    return path


def run_sharded(config: dict, run_dir=None, *, root="runs", scale: ScaleOut, resume: bool = False,
                echo: bool = True) -> dict | None:
    """Run (or ``resume``) ``config`` in shards and chunks; global rank 0 returns the merged
    result (other ranks None). The config is checked on the whole sweep before anything starts."""
    if scale.num_nodes > 1 and run_dir is None:
        raise ConfigError("--num-nodes: give a --run-dir on a file system every node shares")
    if scale.chunk_size is not None:
        _pyarrow()                                   # missing: say so before any learning
    problem = build_problem(config)                  # the whole sweep, checked (cheap: no data)
    check_cuttable(problem)                          # before the run folder opens
    initial_guess(config, problem)
    total = problem.batch
    del problem
    group = _Group(scale)
    opened = None
    if group.rank == 0:
        try:
            opened = str(run_dir) if resume else str(_open(config, run_dir, root, scale, total))
        except Exception as exc:                     # tell the others before raising
            group.broadcast({"error": str(exc)})
            raise
    opened = group.broadcast(opened)
    if isinstance(opened, dict):                     # rank 0 raises it
        return None
    path = Path(opened)
    start = time.perf_counter()
    failure = None
    try:
        for a, b, folder in pieces(total, scale, group.rank):
            _run_piece(config, path, a, b, folder)
    except (Exception, *INTERRUPTS) as exc:
        failure = exc
    failures = group.gather(None if failure is None else _failure(failure))
    result = None
    if group.rank == 0:
        try:
            result = _merge(config, path, scale, total, time.perf_counter() - start)
        finally:
            group.barrier()
    else:
        group.barrier()
    if group.rank != 0:            # rank 0 reports for all (a child exiting non-zero would
        return None                # make Fabric's launcher kill rank 0 before it merges)
    ended = [(r, f) for r, f in enumerate(failures) if f is not None]
    if ended:
        r, f = next(((r, f) for r, f in ended if f["kind"] == "error"), ended[0])
        if f["kind"] == "interrupted":          # resumable as a whole: torch-msql resume RUN_DIR
            raise RunInterrupted(f["signal"], path, int(result.get("iteration") or 0))
        if r == 0:
            raise failure
        error = ConfigError if f["input"] else RuntimeError
        raise error(f"rank {r}: {f['type']}: {f['message']}")
    if echo:
        print(format_summary(result, path) if scale.chunk_size is None else _chunked_summary(result, path))
    return result


def is_sharded(run_dir) -> bool:
    return (Path(run_dir) / LAYOUT).is_file()


def resume_sharded(run_dir, config: dict, args=None) -> dict | None:
    """Go on with an interrupted sharded or chunked run with the layout it started with."""
    path = Path(run_dir)
    if _run_state(path) == "completed":
        raise ConfigError(f"--resume: {run_dir!r} is complete (result.json says completed); nothing to resume")
    layout = json.loads((path / LAYOUT).read_text())
    scale = ScaleOut(**{k: layout[k] for k in ScaleOut.__dataclass_fields__})
    if args is not None and (args.devices, args.num_nodes) not in ((1, 1), (scale.devices, scale.num_nodes)):
        raise ConfigError(f"--devices/--num-nodes: {run_dir!r} was started with {scale.devices} device(s) on "
                          f"{scale.num_nodes} node(s); resume it with the same")
    return run_sharded(config, path, scale=scale, resume=True)


# -- merging (global rank 0) ------------------------------------------------------------------
def _load(path: Path) -> dict | None:
    try:
        return json.loads((path / "result.json").read_text())
    except (OSError, ValueError):
        return None


def _state(results: list[dict | None]) -> str:
    states = [r["run_state"] if r is not None else "interrupted" for r in results]
    return next((s for s in ("failed", "interrupted") if s in states), "completed")


def _all_pieces(total: int, scale: ScaleOut):
    return [p for rank in range(scale.world_size) for p in pieces(total, scale, rank)]


def _merge(config: dict, run_dir: Path, scale: ScaleOut, total: int, wall: float) -> dict:
    parts = _all_pieces(total, scale)
    if scale.chunk_size is None:
        results = [_load(run_dir / folder) for _, _, folder in parts]
        if any(r is None for r in results):      # a shard that never opened: no merged lists
            result = {"name": config["name"], "run_state": _state(results), "episodes": total}
        else:
            result = merge_results(results, [b - a for a, b, _ in parts])
            result["run_state"] = _state(results)
            _log_merged(run_dir, config, result)
    else:
        result = _stream_chunks(config, run_dir, parts, total)
    result["shards"] = {"world_size": scale.world_size, "chunk_size": scale.chunk_size,
                        "pieces": [{"episodes": [a, b], "folder": folder} for a, b, folder in parts]}
    result["wall_time_s"] = wall
    atomic_write_json(run_dir / "result.json", result)
    return result


def merge_results(results: list[dict], sizes: list[int]) -> dict:
    """The result.json of the whole sweep from those of its pieces, in global episode order
    (:func:`.result.merge_result_fields`: the Result type says which fields are per episode)."""
    return merge_result_fields(results, sizes)


def _log_merged(run_dir: Path, config: dict, result: dict) -> None:
    """TensorBoard scalars of the whole sweep (each piece keeps its own in its folder)."""
    bptt = config["learner"]["method"] == "bptt"
    tags = SimpleNamespace(has_kernel=not bptt, schedule_tag="schedule/bptt_horizon" if bptt else "schedule/N_j")
    logger = ScalarLogger(run_dir, config["logging"]["tensorboard"], config, tags)
    for record in result["history"]:
        logger.iteration(record["iteration"], _loggable(record))
    logger.close(result)


def _loggable(record: dict) -> dict:
    """A merged history record for :class:`ScalarLogger`: the None of the episodes of pieces that had
    stopped left out; the excess cost keeps its None (infinite cost) where the episode is there,
    aligned with ``closed_loop_stable``, whose None marks a stopped piece's episodes."""
    out = {k: ([v for v in vals if v is not None] or [math.nan]) if isinstance(vals, list) else vals
           for k, vals in record.items()}
    stable = record.get("closed_loop_stable")
    if isinstance(stable, list):
        kept = [b for b, s in enumerate(stable) if s is not None]
        out["closed_loop_stable"] = [stable[b] for b in kept]
        out["excess_cost"] = [record["excess_cost"][b] for b in kept] if kept else None
    return out


# -- chunked: Parquet table and NPZ arrays ----------------------------------------------------
def _pyarrow():
    try:
        import pyarrow
        import pyarrow.parquet
    except ImportError:
        raise ConfigError(f"--chunk-size writes episodes.parquet, which needs pyarrow: {PARQUET_HINT}") from None
    return pyarrow, pyarrow.parquet


def sweep_parameters(config: dict, total: int, prefix: str = "") -> dict[str, list]:
    """The config's per-episode values: ``{"plant.Ro": [40.0, ...]}`` for every list of
    ``total`` numbers or strings (the sweep's parameters)."""
    found = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            found.update(sweep_parameters(value, total, name + "."))
        elif (isinstance(value, list) and len(value) == total and total > 1
              and all(isinstance(v, (int, float, str)) and not isinstance(v, bool) for v in value)):
            found[name] = value
    return found


def _scalar_columns(result: dict, size: int, prefix: str = "") -> dict[str, list]:
    """Every per-episode list of scalars in a piece's result (the fields :data:`.result.EPISODE_FIELDS`
    declares; nested dicts flattened with '.')."""
    columns = {}
    for key, value in result.items():
        if key in ("history", "shards") or key in ARRAYS:
            continue
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            columns.update(_scalar_columns(value, size, name + "."))
        elif isinstance(value, list) and name in EPISODE_FIELDS and len(value) == size:
            if all(v is None or isinstance(v, (bool, int, float, str)) for v in value):
                columns[name] = value
            elif all(isinstance(v, dict) for v in value):       # status_detail: its scalar fields
                for field in dict.fromkeys(f for v in value for f in v):    # of every status there
                    column = [v.get(field) for v in value]
                    if all(c is None or isinstance(c, (bool, int, float, str)) for c in column):
                        columns[f"{name}.{field}"] = column
    return columns


class _NpzStream:
    """``arrays.npz`` written one piece at a time: each array goes to a .npy file whose header
    gives the whole sweep's shape, its rows appended in global order; the files are then stored
    (uncompressed) into the zip one after the other, so no array is ever held whole."""

    def __init__(self, path: Path, total: int):
        self.path, self.total, self.files = path, total, {}

    def open(self, name: str, row_shape: tuple) -> None:
        handle = open(self.path.with_name(f".{self.path.stem}.{name}.npy.tmp"), "wb")
        np.lib.format.write_array_header_2_0(handle, {
            "descr": np.lib.format.dtype_to_descr(np.dtype(np.float64)), "fortran_order": False,
            "shape": (self.total, *row_shape)})
        self.files[name] = handle

    def add(self, name: str, rows: np.ndarray) -> None:
        self.files[name].write(np.ascontiguousarray(rows, dtype=np.float64).tobytes())

    def close(self, keep: bool) -> None:
        """Close the files; ``keep``: pack them into the NPZ (else only remove them)."""
        for handle in self.files.values():
            handle.close()
        if keep and self.files:
            tmp = self.path.with_name(f".{self.path.name}.tmp")
            with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as archive:
                for name, handle in self.files.items():
                    archive.write(handle.name, f"{name}.npy")
            os.replace(tmp, self.path)
        for handle in self.files.values():
            Path(handle.name).unlink(missing_ok=True)
        self.files.clear()


def _as_array(values) -> np.ndarray:
    """A result.json list of matrices (None where non-finite) as float64."""
    return np.array([[[math.nan if x is None else x for x in row] for row in m] for m in values], dtype=np.float64)


def _stream_chunks(config: dict, run_dir: Path, parts, total: int) -> dict:
    """episodes.parquet and arrays.npz from the pieces, one at a time; the summary result."""
    pa, pq = _pyarrow()
    params = sweep_parameters({k: v for k, v in config.items() if k != "name"}, total)
    writer = schema = None
    npz = _NpzStream(run_dir / "arrays.npz", total)
    table_tmp = run_dir / ".episodes.parquet.tmp"
    states, status, learn, iteration, errors = [], Counter(), 0.0, 0, {"H_error": [], "K_error": []}
    state = "failed"
    try:
        for a, b, folder in parts:
            piece = _load(run_dir / folder)
            states.append(piece)
            if piece is None or piece.get("run_state") != "completed":
                break
            columns = _piece_columns(piece, params, a, b)
            if writer is None:
                schema = _union_schema(pa, run_dir, parts, params)
                writer = pq.ParquetWriter(table_tmp, schema)
                for name in ARRAYS:
                    npz.open(name, _as_array(piece[name]).shape[1:])
            table = pa.table({f.name: pa.array(_cells(columns.get(f.name, [None] * (b - a)), f.type == pa.string()),
                                               type=f.type) for f in schema})
            writer.write_table(table)
            for name in ARRAYS:
                npz.add(name, _as_array(piece[name]))
            status.update(piece["status"])
            learn += piece["learn_time_s"]
            iteration = max(iteration, piece["iteration"])
            for key in errors:
                errors[key] += [e for e in piece[key] if e is not None]
        state = _state(states + [None] * (len(parts) - len(states)))
    finally:
        if writer is not None:
            writer.close()
        done = state == "completed"
        npz.close(keep=done)
    if done:
        os.replace(table_tmp, run_dir / "episodes.parquet")
    else:                                  # written in full when the run completes
        table_tmp.unlink(missing_ok=True)
    first = next((r for r in states if r is not None), {})
    return {
        "name": config["name"], "method": config["learner"]["method"],
        "schedule": config["learner"]["exploration"]["schedule"], "run_state": state,
        "episodes": total, "iteration": iteration, "status_counts": dict(sorted(status.items())),
        **{f"{key}_max": max(values) if values else None for key, values in errors.items()},
        "tables": {"episodes": "episodes.parquet", "arrays": "arrays.npz"} if state == "completed" else None,
        "learn_time_s": learn, "evaluation": {k: first.get("evaluation", {}).get(k) for k in ("steps", "tail")}
        if first.get("evaluation") else None,
    }


def _piece_columns(piece: dict, params: dict, a: int, b: int) -> dict[str, list]:
    """The table's columns of the piece of episodes ``a ... b - 1``."""
    return {"episode": list(range(a, b)), **{k: v[a:b] for k, v in params.items()},
            **_scalar_columns(piece, b - a)}


def _union_schema(pa, run_dir: Path, parts, params: dict):
    """The table's schema over every piece that completed, read once before the table is written:
    a column that only a later chunk has (a status field of a status the first chunk did not
    reach) is kept, and a column with ints in one chunk and floats in another is float."""
    kinds: dict[str, set] = {}
    for a, b, folder in parts:
        piece = _load(run_dir / folder)
        if piece is None or piece.get("run_state") != "completed":
            break                             # the table is not kept then (written on completion)
        for name, values in _piece_columns(piece, params, a, b).items():
            kinds.setdefault(name, set()).update(type(v) for v in values if v is not None)
    return pa.schema([pa.field(name, _arrow_kind(pa, k)) for name, k in kinds.items()])


def _cells(values: list, as_text: bool) -> list:
    """A column's values, as text where the column is text (a mix of strings and numbers)."""
    return [None if v is None else str(v) for v in values] if as_text else values


def _arrow_kind(pa, kinds: set):
    """The column type of values of these Python types (text where they mix beyond numbers)."""
    if bool in kinds and kinds != {bool}:
        return pa.string()
    if kinds == {bool}:
        return pa.bool_()
    if kinds == {int}:
        return pa.int64()
    if kinds and kinds <= {int, float}:
        return pa.float64()
    return pa.string() if str in kinds else pa.float64()


def _chunked_summary(result: dict, run_dir: Path) -> str:
    counts = ", ".join(f"{k}: {v}" for k, v in result["status_counts"].items())
    return (f"run        {run_dir}\nmethod     {result['method']} (schedule {result['schedule']}), "
            f"{result['episodes']} episode(s) in chunks\nstatus     {counts}\n"
            f"max|K - K*| {result['K_error_max']}\ntables     episodes.parquet, arrays.npz\n"
            f"wall time  {result['wall_time_s']:.2f} s")
