"""One sentence on what a config runs, read off the config and the plant it builds (for the
studies' Markdown, so that no plant, probing or cost is typed into their text)."""

from __future__ import annotations

import torch

from ..learning.probing import Probing
from ..run.build import build_problem

__all__ = ["describe", "probing_peak"]


def probing_peak(config: dict, steps: int = 10000) -> float:
    """The largest |probing| of the config's signal (input 1) over ``steps`` steps."""
    ex = config["learner"]["exploration"]
    p = Probing(ex["signal"], ex["scale"], 1, 1, seed=config["seed"])
    return float(torch.stack([p(k) for k in range(steps)]).abs().max())


def _list(v) -> str:
    """A number, a list of numbers (one per episode) or a matrix, briefly."""
    if isinstance(v, (int, float)):
        return f"{v:g}"
    if isinstance(v, list) and all(isinstance(x, (int, float)) for x in v):
        return ", ".join(f"{x:g}" for x in v)
    return str(v)


def describe(config: dict) -> str:
    """``ups_inverter plant (Lf 0.00356 H, ...), |eig A| 0.87, 0.87, T 0.0001 s, reference ...``."""
    problem = build_problem(config)
    c, ex = config, config["learner"]["exploration"]
    plant = c["plant"]
    eig = torch.linalg.eigvals(problem.plant.A[0]).abs().tolist()
    if plant["kind"] == "ups_inverter":
        what = (f"UPS inverter (Lf {_list(plant['Lf'])} H, Cf {_list(plant['Cf'])} F, r {_list(plant['r'])} ohm, "
                f"Ro {_list(plant['Ro'])} ohm, T {_list(plant['T'])} s)")
    else:
        what = f"{plant['kind']} plant (n = {problem.plant.nstates}, m = {problem.plant.ninputs}, " \
               f"p = {problem.plant.noutputs})"
    ref = c["reference"]
    reference = (f"{_list(ref['freq_hz'])} Hz sinusoid of amplitude {_list(ref['amplitude'])}"
                 if ref["kind"] == "sinusoid" else f"exosystem of {problem.exo.nstates} states")
    size = float((problem.exo.Cr[0] @ problem.exo.w0[0]).norm()) if ref["kind"] == "exosystem" else None
    learner = (f"N = {c['learner']['window']}, beta {c['learner']['beta']:g}, {c['learner']['samples']} rows per "
               f"iteration, {ex['schedule']} schedule, {ex['signal']} probing of scale {ex['scale']:g}"
               + (f" (peak {probing_peak(c):.2g})" if ex["signal"] == "paper" else ""))
    return (f"{what}, open-loop |eig A| {', '.join(f'{v:.3g}' for v in eig)}; reference: {reference}"
            + (f" (|r[0]| {size:.3g})" if size is not None else "")
            + f"; Q {_list(c['cost']['Q'])}, R {_list(c['cost']['R'])}, gamma {_list(c['cost']['gamma'])}; {learner}")
