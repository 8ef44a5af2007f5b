"""A validation model against the data: its one-step prediction residual on the measured u, y.

A validation model (``validation:`` of a plant without a model, the model of ``torch-msql fit``)
is only worth its H*, K* if it is the plant that made the data. With inputs and outputs alone,
Lemma 1 (SPEC section 3) is the test: the model's window gives ``x[k] = Mu_x ubar + My_x ybar``
from the N inputs and outputs before k, hence a prediction of the output measured at k,

    y_hat[k] = C x[k] = P [ubar; ybar],     P = C [Mu_x, My_x]   (p x (m + p) N)

and the residual ``r = rms(y - y_hat) / rms(y)`` over the data. Noise-free data of the model's
plant leave rounding (1e-15); a wrong sampling period or another plant leaves the model's error
(1e-3 to 1e-1 on the inverter for a 10% to 2x wrong T).

Measurement noise v (std sigma, white) leaves ``e = v[k] - G_y vbar`` under the right model
(``G_y``: P's ybar block), of mean square ``sigma^2 (p + ||G_y||_F^2)``. No predictor from the
past can remove ``v[k]``, so the best linear one-step predictor on the same windows (least
squares, :func:`prediction_residual`'s ``best``) keeps at least ``sigma^2 p``. So a correct model
stays within ``sqrt(1 + ||G_y||_F^2 / p)`` times the best fit's residual, whatever sigma; the data
refute the model where its residual exceeds :data:`NOISE_SLACK` times that and
:data:`RESIDUAL_FLOOR`. A model error below the noise is not detected (the data cannot tell).
"""

from __future__ import annotations

import contextlib
from typing import NamedTuple

import torch

from .problem import LoopState, TrackingProblem
from .reconstruction import reconstruction_matrices

__all__ = ["Residual", "predictor", "prediction_residual", "residual_report", "mismatch_text", "DataRecorder",
           "recording", "check_fields", "RESIDUAL_FLOOR", "NOISE_SLACK", "MIN_ROWS"]

# Below this relative residual the model fits to the precision of its numbers: rounding leaves
# 1e-15, a log of six significant digits about 1e-6 (as fit's EXOSYSTEM_RTOL).
RESIDUAL_FLOOR = 1e-5
# Margin on the noise bound for the finite sample: the least-squares fit overfits by about
# d / rows (d = (m + p) N regressors) and the ratio of two sample mean squares fluctuates by a few
# 1 / sqrt(rows); with rows >= MIN_ROWS d both stay below 20%.
NOISE_SLACK = 1.5
# Rows per regressor below which the data are too few to judge the model.
MIN_ROWS = 10


class Residual(NamedTuple):
    """Per episode ``(batch,)``: the model's relative one-step residual, the best linear
    predictor's, ``bound`` (the ratio between them that measurement noise explains, slack
    included), and ``mismatch`` (the data refute the model); ``rows``: the windows judged."""

    relative: torch.Tensor
    best: torch.Tensor
    bound: torch.Tensor
    mismatch: torch.Tensor
    rows: int


def predictor(model: TrackingProblem) -> torch.Tensor:
    """``P (batch, p, (m + p) N)``: ``y_hat[k] = P [ubar; ybar]`` of the model's plant (module doc)."""
    plant, n = model.plant, model.plant.nstates
    Mu, My, _ = reconstruction_matrices(plant.A, plant.B, plant.C, model.exo.F, model.window)
    return plant.C @ torch.cat([Mu[:, :n], My[:, :n]], -1)


def prediction_residual(model: TrackingProblem, phi: torch.Tensor, y: torch.Tensor) -> Residual:
    """The model's one-step prediction residual on windows ``phi = [ubar; ybar] (batch, rows, (m + p) N)``
    and the outputs measured after them ``y (batch, rows, p)`` (module doc)."""
    batch, rows, d = phi.shape
    p = y.shape[-1]
    P = predictor(model).to(phi.dtype).expand(batch, p, d)
    size = y.pow(2).sum(-1).mean(-1).sqrt()
    tiny = torch.finfo(phi.dtype).tiny
    rms = lambda e: e.pow(2).sum(-1).mean(-1).sqrt() / size.clamp_min(tiny)  # noqa: E731
    relative = rms(y - phi @ P.transpose(-1, -2))
    scale = phi.abs().amax(1, keepdim=True).clamp_min(tiny)            # columns of one size
    theta = torch.linalg.lstsq((phi / scale).cpu(), y.cpu(), driver="gelsd").solution.to(phi.device)
    best = rms(y - (phi / scale) @ theta)
    G = P[..., d - p * model.window:]
    bound = NOISE_SLACK * (1 + G.pow(2).sum((-1, -2)) / p).sqrt()
    judged = (size > 0) & (rows >= MIN_ROWS * d)
    mismatch = judged & (relative > RESIDUAL_FLOOR) & (relative > bound * best)
    return Residual(relative, best, bound, mismatch, rows)


def residual_report(res: Residual) -> dict:
    """The check as result.json has it (``validation_check``)."""
    from ..formatting import json_floats
    return {"residual": json_floats(res.relative), "best_linear_residual": json_floats(res.best),
            "noise_bound": json_floats(res.bound), "rows": res.rows, "mismatch": res.mismatch.cpu().tolist(),
            "floor": RESIDUAL_FLOOR}


def mismatch_text(res: Residual, what: str) -> str | None:
    """One sentence on the first refuted episode (None: none), ``what``: the data, for the message."""
    bad = torch.nonzero(res.mismatch.cpu()).flatten().tolist()
    if not bad:
        return None
    b = bad[0]
    r, best, bound = (float(t[b]) for t in (res.relative, res.best, res.bound))
    ratio = f"{r / best:.3g} times" if best > 0 else "infinitely above"
    return (f"the validation model does not fit {what}: it predicts y one step ahead with a relative "
            f"residual {r:.3g} in episode {b} ({len(bad)} of {res.mismatch.numel()} episode(s)), {ratio} the "
            f"best linear predictor's {best:.3g} (measurement noise explains up to {bound:.3g} times)")


class DataRecorder:
    """A step hook (innermost, next to the plant) keeping, for every step of a black-box plant
    whose window holds N samples since its reset, ``[ubar; ybar]`` before the step and the output
    measured at it: the data the learner collected, as the plant gave them (applied inputs,
    measurement noise)."""

    def __init__(self, problem: TrackingProblem):
        self.problem = problem
        self.phi: list[torch.Tensor] = []
        self.y: list[torch.Tensor] = []

    def __call__(self, state: LoopState, u, noisy, step):
        problem = self.problem
        full = problem.plant.steps >= problem.window
        out = step(state, u, noisy)
        if full:
            r = problem.recon
            self.phi.append(problem.zp(state)[..., :(r.ninputs + r.noutputs) * r.window].detach())
            self.y.append(out[0].window.ybar[..., 0, :].detach())
        return out

    def residual(self, model: TrackingProblem) -> Residual | None:
        """The check on what was recorded (None: nothing was)."""
        if not self.phi:
            return None
        phi, y = torch.stack(self.phi, 1), torch.stack(self.y, 1)
        # a NaN or Inf the plant gave is the monitor's (non_finite), not a model mismatch: its rows
        # become zero, which changes neither least squares nor the ratio of the two RMS
        finite = (torch.isfinite(phi).all(-1) & torch.isfinite(y).all(-1)).unsqueeze(-1)
        return prediction_residual(model, torch.where(finite, phi, 0.0), torch.where(finite, y, 0.0))


@contextlib.contextmanager
def recording(problem: TrackingProblem):
    """``with recording(problem) as recorder:`` a :class:`DataRecorder` on the plant's steps
    meanwhile, where the problem has a validation model to check (else None)."""
    if getattr(problem, "validation", None) is None:
        yield None
        return
    recorder = DataRecorder(problem)
    with problem.step_hook(recorder, innermost=True):
        yield recorder


def check_fields(problem: TrackingProblem, recorder: DataRecorder | None) -> dict:
    """``{"validation_check": ...}`` for result.json (``warning``: one line, or None), or ``{}``
    where nothing was checked."""
    res = recorder.residual(problem.validation) if recorder is not None else None
    if res is None:
        return {}
    text = mismatch_text(res, "the data the plant gave")
    warning = None if text is None else (text + "; H*, K* and the errors then belong to another plant: "
                                                "check validation (its T, its matrices)")
    return {"validation_check": {**residual_report(res), "warning": warning}}
