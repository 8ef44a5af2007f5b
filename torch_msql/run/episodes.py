"""A contiguous range of a sweep's episodes as a problem of its own (a shard or a chunk).

The whole sweep's problem is built (and checked) from the config, then cut: every per-episode
tensor keeps its rows ``start ... stop - 1`` and the cut problem remembers their global indices
(:attr:`TrackingProblem.episodes`), which key the random draws (:mod:`torch_msql.system.draws`),
so episode i learns on the same numbers in any range that holds it.
"""

from __future__ import annotations

import torch

from ..errors import ConfigError
from ..system.exosystem import Exosystem
from ..system.plant import LinearPlant
from ..system.problem import TrackingProblem
from ..system.servo import carry_servo

__all__ = ["select_episodes", "split_range", "check_cuttable"]


def split_range(start: int, stop: int, parts: int) -> list[tuple[int, int]]:
    """``start ... stop - 1`` in ``parts`` contiguous ranges of near-equal length (the first
    ones one longer); empty ranges where there are fewer episodes than parts."""
    total = stop - start
    bounds = [start + i * (total // parts) + min(i, total % parts) for i in range(parts + 1)]
    return list(zip(bounds[:-1], bounds[1:]))


def check_cuttable(problem: TrackingProblem) -> None:
    """Refuse (ConfigError) a problem whose plant cannot be cut into ranges of episodes: only a
    :class:`LinearPlant` can (a plant seen through reset/step keeps its episodes to itself)."""
    if type(problem.plant) is not LinearPlant:
        raise ConfigError(f"--devices/--chunk-size: the plant {type(problem.plant).__name__} cannot be "
                          "cut into ranges of episodes; run it in one process without --chunk-size")


def select_episodes(problem: TrackingProblem, start: int, stop: int) -> TrackingProblem:
    """Episodes ``start ... stop - 1`` of ``problem`` (global indices kept), with its noise."""
    if not 0 <= start < stop <= problem.batch:
        raise ValueError(f"episodes {start}..{stop - 1} are not in a batch of {problem.batch}")
    check_cuttable(problem)
    cut = lambda t: t[start:stop].clone()  # noqa: E731
    p, e = problem.plant, problem.exo
    part = TrackingProblem(LinearPlant(cut(p.A), cut(p.B), cut(p.C)), Exosystem(cut(e.F), cut(e.w0), cut(e.Cr)),
                           cut(problem.Q), cut(problem.R), cut(problem.gamma), problem.window, cut(problem.x0),
                           batch=stop - start, check=False)
    carry_servo(problem, part, slice(start, stop))
    base = torch.arange(problem.batch) if problem.episodes is None else problem.episodes
    part.episodes = base[start:stop].clone()
    if problem.noise is not None:
        noise = problem.noise.select(start, stop)
        part.noise = noise if noise.enabled else None
    return part
