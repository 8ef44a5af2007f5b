"""Keyed draws, shards over processes (Lightning Fabric, gloo), chunks, and their resume.

Truths used: the splitmix64 hash on Python integers (the reference algorithm, mod 2^64); the
standard normal's moments and tail mass; and, for shards and chunks, the single-process run of
the same config (an episode's numbers may not depend on which other episodes share its batch,
so the sharded result must equal the single run's bit for bit, not only to rounding).
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import torch_msql.run.sharded as sharded
from torch_msql.errors import ConfigError
from torch_msql.learning.probing import Probing
from torch_msql.run import train_command
from torch_msql.run.build import build_learner, build_problem
from torch_msql.run.config import apply_overrides, load_config
from torch_msql.run.episodes import select_episodes
from torch_msql.run.experiment import TIMING_FIELDS, RunInterrupted, run_experiment
from torch_msql.run.sharded import ALIGN, ScaleOut, pieces, resume_sharded, run_sharded
from torch_msql.system.draws import keyed_bits, keyed_normal
from torch_msql.system.evaluation import excited_windows
from torch_msql.system.noise import Noise

ROOT = Path(__file__).resolve().parents[2]
RO_SWEEP = ROOT / "configs" / "ro_sweep.yaml"
MASK = (1 << 64) - 1


def _splitmix(z: int) -> int:
    z = (z + 0x9E3779B97F4A7C15) & MASK
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
    return z ^ (z >> 31)


def test_keyed_bits_are_splitmix64_of_the_key():
    episodes = [0, 3, 2 ** 40 + 7]
    bits = keyed_bits(123, 2, torch.tensor(episodes), 99, 4)
    for i, e in enumerate(episodes):
        for j in range(4):
            head = _splitmix((_splitmix(123) + 2) & MASK)
            key = _splitmix((_splitmix((head + e) & MASK) + 99) & MASK)
            assert int(bits[i, j]) & MASK == _splitmix((key + j) & MASK)


def test_keyed_normals_are_standard_normal():
    """200,000 draws: mean, variance, tail mass and lag correlation within 5 standard errors."""
    z = keyed_normal(0, 1, torch.arange(20_000), 7, (10,)).flatten()
    n = z.numel()
    assert abs(float(z.mean())) < 5 / math.sqrt(n)
    assert abs(float(z.var()) - 1) < 5 * math.sqrt(2 / n)
    tail = float((z.abs() > 1.96).double().mean())
    assert abs(tail - 0.05) < 5 * math.sqrt(0.05 * 0.95 / n)
    assert abs(float((z[1:] * z[:-1]).mean())) < 5 / math.sqrt(n)
    other_step = keyed_normal(0, 1, torch.arange(20_000), 8, (10,)).flatten()
    assert abs(float((z * other_step).mean())) < 5 / math.sqrt(n)


def test_episode_draws_do_not_depend_on_the_batch():
    """Episode i's probing, noise and evaluation windows: the same in a batch of 4 (episodes
    4..7 of the sweep) as in the batch of 16, bit for bit."""
    small = Probing("gaussian", 0.5, 4, 2, seed=3, episodes=torch.arange(4, 8))
    large = Probing("gaussian", 0.5, 16, 2, seed=3)
    for k in (0, 1, 17):
        assert torch.equal(small(k), large(k)[4:8])
    noise_small = Noise(0.1, 0.2, 4, seed=5, episodes=torch.arange(4, 8))
    noise_large = Noise(0.1, 0.2, 16, seed=5)
    for shape in ((2,), (30, 2)):
        y = torch.zeros(16, *shape, dtype=torch.float64)
        assert torch.equal(noise_small.measure(y[4:8]), noise_large.measure(y)[4:8])
        assert torch.equal(noise_small.disturb(y[4:8]), noise_large.disturb(y)[4:8])
    config = apply_overrides(load_config(RO_SWEEP), [f"plant.Ro={[40.0 + i for i in range(16)]}"])
    problem = build_problem(config)
    part = select_episodes(problem, 4, 8)
    whole, cut = excited_windows(problem, 3, seed=1), excited_windows(part, 3, seed=1)
    assert torch.equal(whole.x[4:8], cut.x) and torch.equal(whole.window.ubar[4:8], cut.window.ubar)


@pytest.mark.slow
def test_noisy_learning_does_not_depend_on_the_shards():
    """Gaussian probing, measurement noise and process disturbance on configs/ro_sweep.yaml (at
    1e-9 every episode stalls at its noise floor, not_converged): the shards of a 2- and a
    3-process run learn every episode's H and K exactly as the whole batch does."""
    config = _config("learner.exploration.signal=gaussian", "learner.exploration.scale=0.01",
                     "noise.measurement=1e-9", "noise.process=1e-9", "learner.max_iterations=10")

    def learn(start, stop):
        learner = build_learner(config, select_episodes(build_problem(config), start, stop))
        while not learner.done:
            learner.step()
        return learner

    whole = learn(0, 21)
    assert set(whole.status()) == {"not_converged"}            # the noise is felt
    for world in (2, 3):
        parts = [learn(a, b) for r in range(world) for a, b, _ in pieces(21, ScaleOut(devices=world), r)]
        assert torch.equal(torch.cat([p.H for p in parts]), whole.H)
        assert torch.equal(torch.cat([p.K for p in parts]), whole.K)


def test_noise_counters_resume_the_same_draws():
    a = Noise(0.1, 0.1, 3, seed=2)
    y = torch.zeros(3, 1, dtype=torch.float64)
    a.measure(y), a.disturb(y), a.measure(y)
    b = Noise(0.1, 0.1, 3, seed=2)
    b.load_state_dict(a.state_dict())
    assert torch.equal(a.measure(y), b.measure(y)) and torch.equal(a.disturb(y), b.disturb(y))


@pytest.mark.parametrize("total,world,chunk", [(21, 2, None), (21, 3, 8), (5, 4, None), (100, 3, 16)])
def test_pieces_cover_the_sweep_in_order(total, world, chunk):
    scale = ScaleOut(devices=world, chunk_size=chunk)
    parts = [p for r in range(world) for p in pieces(total, scale, r)]
    assert [a for a, _, _ in parts] == [0] + [b for _, b, _ in parts[:-1]] and parts[-1][1] == total
    assert all(a % ALIGN == 0 for a, _, _ in parts)
    assert len({folder for _, _, folder in parts}) == len(parts)


def _config(*overrides):
    return apply_overrides(load_config(RO_SWEEP), ["logging.tensorboard=false", *overrides])


def _without_timing(result: dict) -> dict:
    return {k: v for k, v in result.items() if k not in (*TIMING_FIELDS, "shards")}


@pytest.mark.slow
def test_two_processes_equal_one_process_bit_for_bit(tmp_path):
    """`--devices 2` on configs/ro_sweep.yaml (21 episodes, two gloo processes): every episode's
    H and K, and all of result.json but the timings, equal the single-process run's exactly."""
    single = run_experiment(_config(), tmp_path / "single", echo=False)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch_msql.train", "--config", str(RO_SWEEP),
                           "--set", "logging.tensorboard=false", "--run-dir", str(tmp_path / "two"),
                           "--devices", "2"], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    merged = json.loads((tmp_path / "two" / "result.json").read_text())
    assert [p["folder"] for p in merged["shards"]["pieces"]] == ["shards/rank_0", "shards/rank_1"]
    assert merged["H"] == single["H"] and merged["K"] == single["K"]
    assert _without_timing(merged) == _without_timing(json.loads(json.dumps(single)))


def _sigint_at(iteration: int):
    def hook(learner, record):
        if learner.iteration == iteration:
            os.kill(os.getpid(), signal.SIGINT)
    return hook


@pytest.mark.slow
def test_interrupted_shard_resumes_in_two_processes(tmp_path):
    """A 2-device run whose shard 1 (episodes 16..20) was interrupted after its first iteration
    and shard 0 completed: `torch-msql resume` keeps shard 0, resumes shard 1 from its own
    checkpoint in the second process, and merges the single-process result."""
    config = _config()
    single = run_experiment(config, tmp_path / "single", echo=False)
    scale = ScaleOut(devices=2)
    run_dir = sharded._open(config, tmp_path / "two", "runs", scale, 21)
    (a0, b0, f0), (a1, b1, f1) = pieces(21, scale, 0) + pieces(21, scale, 1)
    run_experiment(config, run_dir / f0, echo=False, episodes=(a0, b0))
    with pytest.raises(RunInterrupted):
        run_experiment(config, run_dir / f1, echo=False, episodes=(a1, b1), on_iteration=_sigint_at(1))
    kept = (run_dir / f0 / "result.json").read_text()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch_msql.train", "--resume", str(run_dir)],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (run_dir / f0 / "result.json").read_text() == kept            # not run again
    merged = json.loads((run_dir / "result.json").read_text())
    assert merged["H"] == single["H"] and merged["K"] == single["K"]
    assert merged["status"] == single["status"] and merged["run_state"] == "completed"


def test_several_processes_need_the_command_line(tmp_path):
    with pytest.raises(ConfigError, match="need the command line"):
        run_sharded(_config(), tmp_path / "run", scale=ScaleOut(devices=2), echo=False)
    assert not (tmp_path / "run").exists()


def _npz(path):
    with np.load(path) as z:
        return {k: z[k] for k in z}


@pytest.mark.slow
def test_chunks_equal_the_unchunked_run(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    config = _config()
    single = run_experiment(config, tmp_path / "single", echo=False)
    summary = run_sharded(config, tmp_path / "chunked", scale=ScaleOut(chunk_size=8), echo=False)
    assert summary["run_state"] == "completed" and summary["episodes"] == 21
    assert summary["status_counts"] == {"ok": 21}
    assert len(summary["shards"]["pieces"]) == 3
    arrays = _npz(tmp_path / "chunked" / "arrays.npz")
    for key in ("H", "K", "H_star", "K_star"):
        assert np.array_equal(arrays[key], np.array(single[key]))
    table = pq.read_table(tmp_path / "chunked" / "episodes.parquet").to_pydict()
    assert table["episode"] == list(range(21)) and table["plant.Ro"] == config["plant"]["Ro"]
    for key in ("status", "K_error", "H_error", "iterations", "transitions"):
        assert table[key] == single[key]
    assert table["evaluation.tracking_rms"] == single["evaluation"]["tracking_rms"]
    assert summary["K_error_max"] == max(single["K_error"])


@pytest.mark.slow
def test_interrupted_chunk_resumes_to_the_same_result(tmp_path, monkeypatch):
    """SIGINT in chunk 1 (episodes 8..15) after its first iteration: chunk 0 is kept, chunk 1
    resumes from its own checkpoint, chunk 2 starts; the result equals the uninterrupted run."""
    pytest.importorskip("pyarrow")
    config = _config()
    single = run_experiment(config, tmp_path / "single", echo=False)
    real = sharded.run_experiment

    def interrupt_chunk_1(cfg, path, **kwargs):
        hook = _sigint_at(1) if kwargs["episodes"] == (8, 16) and not kwargs["resume"] else None
        return real(cfg, path, on_iteration=hook, **kwargs)

    monkeypatch.setattr(sharded, "run_experiment", interrupt_chunk_1)
    run_dir = tmp_path / "chunked"
    with pytest.raises(RunInterrupted):
        run_sharded(config, run_dir, scale=ScaleOut(chunk_size=8), echo=False)
    assert json.loads((run_dir / "result.json").read_text())["run_state"] == "interrupted"
    assert json.loads((run_dir / "shards/rank_0/chunk_1/result.json").read_text())["run_state"] == "interrupted"
    assert not (run_dir / "shards/rank_0/chunk_2").exists()
    assert train_command.main(["--resume", str(run_dir)]) == 0          # the CLI's resume path
    with pytest.raises(ConfigError, match="complete"):
        resume_sharded(run_dir, config)
    arrays = _npz(run_dir / "arrays.npz")
    assert np.array_equal(arrays["H"], np.array(single["H"])) and np.array_equal(arrays["K"], np.array(single["K"]))


def test_chunks_without_pyarrow_say_how_to_install_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    with pytest.raises(ConfigError, match=r'pip install -e "\.\[parquet\]"'):
        run_sharded(_config(), tmp_path / "run", scale=ScaleOut(chunk_size=8), echo=False)
    assert not (tmp_path / "run").exists()


def test_merge_keeps_global_order_and_fills_stopped_shards():
    """Shard 0 (2 episodes) stopped after 1 iteration, shard 1 (1 episode) after 2: lists in
    global order, the stopped shard's episodes None in iteration 2, scalars kept."""
    a = {"episodes": 2, "iteration": 1, "K": [[[1.0]], [[2.0]]], "status": ["ok", "ok"],
         "evaluation": {"steps": 10, "tracking_rms": [0.1, 0.2]}, "learn_time_s": 1.0,
         "history": [{"iteration": 1, "N_j": 3, "dH": [0.5, 0.6], "H_error": None}]}
    b = {"episodes": 1, "iteration": 2, "K": [[[3.0]]], "status": ["diverged"],
         "evaluation": {"steps": 10, "tracking_rms": [0.3]}, "learn_time_s": 2.0,
         "history": [{"iteration": 1, "N_j": 3, "dH": [0.7], "H_error": None},
                     {"iteration": 2, "N_j": 4, "dH": [0.8], "H_error": None}]}
    merged = sharded.merge_results([a, b], [2, 1])
    assert merged["K"] == [[[1.0]], [[2.0]], [[3.0]]] and merged["status"] == ["ok", "ok", "diverged"]
    assert merged["evaluation"] == {"steps": 10, "tracking_rms": [0.1, 0.2, 0.3]}
    assert merged["episodes"] == 3 and merged["iteration"] == 2 and merged["learn_time_s"] == 3.0
    # H_error is None without a truth: it stays None, in the stopped shard's record too
    assert merged["history"] == [{"iteration": 1, "N_j": 3, "dH": [0.5, 0.6, 0.7], "H_error": None},
                                 {"iteration": 2, "N_j": 4, "dH": [None, None, 0.8], "H_error": None}]


def test_merged_tensorboard_record_keeps_infinite_costs_and_skips_stopped_pieces():
    """In a merged history record, None in closed_loop_stable marks a stopped piece's episode (left
    out), None in excess_cost beside a present episode is an infinite cost (kept as inf)."""
    from torch_msql.run.sharded import _loggable
    record = {"iteration": 3, "N_j": 1, "dH": [1e-3, None, None], "rank": [6, None, None],
              "excess_cost": [1e-4, None, None], "closed_loop_stable": [True, False, None]}
    out = _loggable(record)
    assert out["closed_loop_stable"] == [True, False] and out["excess_cost"] == [1e-4, None]
    assert out["dH"] == [1e-3] and out["rank"] == [6]
    gone = _loggable({**record, "closed_loop_stable": [None] * 3, "excess_cost": [None] * 3})
    assert gone["excess_cost"] is None and gone["closed_loop_stable"] == []


def test_parquet_columns_take_every_status_detail_field():
    """A field that only some statuses have (here ``held`` on the second episode) is a column too,
    None where an episode lacks it."""
    from torch_msql.run.sharded import _scalar_columns
    piece = {"status": ["ok", "held_gain"], "status_detail": [{"status": "ok", "rank": 6},
                                                                {"status": "held_gain", "rank": 5, "held": 2}]}
    columns = _scalar_columns(piece, 2)
    assert columns["status_detail.held"] == [None, 2] and columns["status_detail.rank"] == [6, 5]


def test_chunked_table_keeps_columns_a_later_chunk_first_has(tmp_path):
    """The Parquet schema is the union over the chunks: a status field only the second chunk's
    episodes have, and a column of ints in one chunk and floats in the other, both survive."""
    pq = pytest.importorskip("pyarrow.parquet")
    from torch_msql.run.sharded import _stream_chunks

    def piece(detail, iterations):
        eye = [[[1.0, 0.0], [0.0, 1.0]]] * 2
        return {"run_state": "completed", "status": [d["status"] for d in detail], "status_detail": detail,
                "iterations": iterations, "learn_time_s": 0.1, "iteration": 3, "H_error": [1e-12, 2e-12],
                "K_error": [1e-10, 3e-10], "H": eye, "K": eye, "H_star": eye, "K_star": eye}

    first = piece([{"status": "ok", "iteration": 3}] * 2, [3, 3])
    second = piece([{"status": "ok", "iteration": 2}, {"status": "held_gain", "iteration": 3, "held": 4}], [2.0, 3.5])
    for name, result in (("c0", first), ("c1", second)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "result.json").write_text(json.dumps(result))
    config = {"name": "t", "learner": {"method": "value_iteration", "exploration": {"schedule": "window_start"}}}
    summary = _stream_chunks(config, tmp_path, [(0, 2, "c0"), (2, 4, "c1")], 4)
    assert summary["run_state"] == "completed"
    table = pq.read_table(tmp_path / "episodes.parquet").to_pydict()
    assert table["status_detail.held"] == [None, None, None, 4]
    assert table["iterations"] == [3.0, 3.0, 2.0, 3.5]
    assert table["episode"] == [0, 1, 2, 3]


def _list_paths(value, n: int, path: str = "") -> tuple[set, set]:
    """``(episode_paths, record_paths)``: the dotted paths of the lists of ``n`` entries in a
    result (three episodes, two iterations: no other list of the results has three entries at
    those paths), and, for the lists of per-iteration records, ``"list.field"`` of their fields
    with ``n`` entries."""
    from torch_msql.run.result import ITERATION_RECORDS
    episodes, records = set(), set()
    if isinstance(value, dict):
        for key, item in value.items():
            e, r = _list_paths(item, n, f"{path}.{key}" if path else key)
            episodes |= e
            records |= r
    elif isinstance(value, list) and path in ITERATION_RECORDS:
        for record in value:
            records |= {f"{path}.{k}" for k, v in record.items() if isinstance(v, list) and len(v) == n}
    elif isinstance(value, list) and len(value) == n:
        episodes.add(path)
    return episodes, records


@pytest.mark.slow
def test_the_declared_per_episode_fields_are_those_every_method_writes(tmp_path):
    """What the shard merge concatenates (result.EPISODE_FIELDS and the records' fields) is exactly
    what the runs write per episode, for every method, the guard, the servo formulation and a
    Gymnasium plant with a validation model: nothing per episode is left undeclared (it would be
    listed per piece), and nothing declared is of another length."""
    from torch_msql.run.result import EPISODE_FIELDS, ITERATION_RECORDS
    sys.path.insert(0, str(ROOT / "examples"))
    import saturating_inverter
    common = ["learner.max_iterations=2", "logging.tensorboard=false", "evaluation.steps=200"]
    three = ["plant.Ro=[45.0, 50.0, 55.0]"]
    runs = [("ro_sweep.yaml", three), ("paper_policy_iteration.yaml", three), ("hybrid_gamma099.yaml", three),
            ("paper_identify.yaml", three), ("bptt.yaml", three), ("critic.yaml", three),
            ("bursts.yaml", ["cost.gamma=[0.009, 0.5, 0.9]"]), ("servo.yaml", three),
            (saturating_inverter.CONFIG, [])]
    seen_episodes, seen_records = set(), set()
    for i, (config, extra) in enumerate(runs):
        config = load_config(ROOT / "configs" / config) if isinstance(config, str) else config
        result = run_experiment(apply_overrides(config, common + extra), tmp_path / str(i), echo=False)
        assert result["episodes"] == 3 and len(result["history"]) == 2
        episodes, records = _list_paths(result, 3)
        assert episodes <= EPISODE_FIELDS, (config.get("name"), episodes - EPISODE_FIELDS)
        declared = {p for p in EPISODE_FIELDS if _present(result, p)}
        assert declared <= episodes, (config.get("name"), declared - episodes)
        for path in records:
            head, field = path.rsplit(".", 1)
            assert ITERATION_RECORDS[head] is None or field in ITERATION_RECORDS[head], path
        seen_episodes |= episodes
        seen_records |= records
    assert seen_episodes == EPISODE_FIELDS      # every declared field is written by some run
    assert {p.rsplit(".", 1)[1] for p in seen_records if p.startswith("history.")} == ITERATION_RECORDS["history"]


def _present(result: dict, path: str) -> bool:
    """The field at the dotted ``path`` exists and is not None."""
    value = result
    for part in path.split("."):
        if not isinstance(value, dict) or value.get(part) is None:
            return False
        value = value[part]
    return True
