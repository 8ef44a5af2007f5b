"""The internal-model (servo) formulation: tracking as regulation of an error system (SPEC section 8).

Let ``phi(z) = z^d + a_{d-1} z^{d-1} + ... + a_0`` be the monic minimal polynomial of the
reference generator's F. Filtering the input and the state with it,

    v[k] = u[k] + a_{d-1} u[k-1] + ... + a_0 u[k-d],        xi[k] likewise from x,

gives ``xi[k+1] = A xi[k] + B v[k]`` and ``e[k] + a_{d-1} e[k-1] + ... + a_0 e[k-d] = C xi[k]``
for ``e = y - Cr w``, because phi annihilates every reference F generates. The error system,
state ``s[k] = (xi[k], e[k-1], ..., e[k-d])`` of size ``n + p d``, input v (m), output e (p),

    s[k+1] = Ae s[k] + Be v[k],     e[k] = Ce s[k],

is an ordinary regulation problem that w does not enter. Its cost ``sum gamma^k (e'Qe + v'Rv)``
is finite at gamma = 1 and its optimum drives e to zero for every reference F generates. The
controller is ``v = -K zp`` with zp the window of past v and e, and ``u = v / phi(q)``:
``u[k] = v[k] - a_{d-1} u[k-1] - ... - a_0 u[k-d]``.

Shapes, batch first: ``F (batch, q, q)``, ``a (batch, d)`` (``a[:, i]`` is ``a_i``),
``A (batch, n, n)``, ``B (batch, n, m)``, ``C (batch, p, n)``, ``Cr (batch, p, q)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..errors import PlantError
from .assumptions import check_assumptions
from .exosystem import Exosystem
from .plant import LinearPlant
from .problem import TrackingProblem

__all__ = ["FORMULATIONS", "InternalModel", "ServoParts", "carry_servo", "servo_problem", "InternalModelPlant",
           "black_box_servo_problem", "no_reference", "reference_peak", "minimal_polynomial", "error_system",
           "error_initial_state", "check_servo", "servo_controller", "servo_state_names"]

# cost.formulation: lqt is the paper's discounted tracking cost; servo this module's error system.
FORMULATIONS = ("lqt", "servo")

# Relative size below which a Krylov direction of F counts as dependent on the earlier ones.
MINPOLY_RTOL = 1e-9
# sigma_min / sigma_max of [A - lambda I, B; C, 0] below which lambda counts as a plant zero.
ZERO_RTOL = 1e-9


def minimal_polynomial(F: torch.Tensor, rtol: float = MINPOLY_RTOL) -> torch.Tensor:
    """Coefficients ``a (batch, d)`` of the monic minimal polynomial of each ``F (batch, q, q)``:
    the smallest d with ``F^d = -(a_{d-1} F^{d-1} + ... + a_0 I)``, from the Krylov sequence of
    ``vec(F^i)`` (least squares on the earlier powers, dependence judged relative to their size).
    Every episode must have the same degree (the controller's size); else one :class:`PlantError`."""
    Fn = F.detach().cpu().numpy().astype(float)
    batch, q, _ = Fn.shape
    coefficients = []
    for b in range(batch):
        powers = [np.eye(q).reshape(-1)]
        for d in range(1, q + 1):
            nxt = (Fn[b] @ powers[-1].reshape(q, q)).reshape(-1)
            basis = np.stack(powers, -1)                                   # (q*q, d)
            coef, *_ = np.linalg.lstsq(basis, -nxt, rcond=None)
            scale = max(np.abs(basis).max(), np.abs(nxt).max())
            if np.abs(basis @ coef + nxt).max() <= rtol * scale:
                coefficients.append(coef)
                break
            powers.append(nxt)
    degrees = {len(c) for c in coefficients}
    if len(degrees) != 1:
        raise PlantError(f"reference: the episodes' F have minimal polynomials of different degrees "
                         f"{sorted(degrees)}; the servo formulation needs one internal-model size for the "
                         "batch (run them as separate configs)")
    return torch.as_tensor(np.stack(coefficients), dtype=F.dtype, device=F.device)


@dataclass
class InternalModel:
    """The internal model of a batch of references: ``a (batch, d)`` of phi, and ``Cr (batch, p, q)``."""

    a: torch.Tensor
    Cr: torch.Tensor

    @classmethod
    def of(cls, F: torch.Tensor, Cr: torch.Tensor) -> "InternalModel":
        return cls(minimal_polynomial(F), Cr)

    @property
    def degree(self) -> int:
        return self.a.shape[-1]


def error_system(A: torch.Tensor, B: torch.Tensor, C: torch.Tensor, a: torch.Tensor):
    """``Ae (batch, n + p d, n + p d)``, ``Be (batch, n + p d, m)``, ``Ce (batch, p, n + p d)`` of the
    error system (module docstring); its state is ``(xi[k], e[k-1], ..., e[k-d])``."""
    batch, n, m = B.shape
    p, d = C.shape[-2], a.shape[-1]
    ne = n + p * d
    like = dict(dtype=A.dtype, device=A.device)
    eye = torch.eye(p, **like)
    Ce = torch.zeros(batch, p, ne, **like)
    Ce[:, :, :n] = C
    for j in range(1, d + 1):                 # e[k] = C xi[k] - sum_j a_{d-j} e[k-j]
        Ce[:, :, n + (j - 1) * p:n + j * p] = -a[:, d - j].reshape(batch, 1, 1) * eye
    Ae = torch.zeros(batch, ne, ne, **like)
    Ae[:, :n, :n] = A
    Ae[:, n:n + p] = Ce                        # the newest error is this step's output
    for j in range(1, d):                      # the older ones shift by one
        Ae[:, n + j * p:n + (j + 1) * p, n + (j - 1) * p:n + j * p] = eye
    Be = torch.zeros(batch, ne, m, **like)
    Be[:, :n] = B
    return Ae, Be, Ce


def error_initial_state(A, C, F, Cr, a, x0: torch.Tensor, w0: torch.Tensor):
    """The error-system state ``s0 (batch, n + p d)`` and the reference state ``(batch, q)`` after d
    steps of zero input from ``x0 (batch, n)`` and ``w0 (batch, q)`` (the plant at rest when x0 = 0):
    ``xi[d] = phi(A) x0``, ``e[i] = C A^i x0 - Cr F^i w0`` for i < d. Returns ``(s0, F^d w0)``."""
    d = a.shape[-1]
    x, w, errors = x0, w0, []
    xi = a[:, :1] * x0
    for i in range(d):
        errors.append((C @ x.unsqueeze(-1))[..., 0] - (Cr @ w.unsqueeze(-1))[..., 0])
        x = (A @ x.unsqueeze(-1))[..., 0]
        w = (F @ w.unsqueeze(-1))[..., 0]
        xi = xi + (a[:, i + 1:i + 2] if i + 1 < d else 1.0) * x
    return torch.cat([xi] + errors[::-1], -1), w


def _rank_deficient(M: np.ndarray, rows: int) -> np.ndarray:
    """Per matrix of ``M (..., r, c)``: rank below ``rows`` (one batched SVD, each matrix as alone)."""
    if M.shape[-1] < rows or M.shape[-2] < rows:
        return np.ones(M.shape[:-2], dtype=bool)
    s = np.linalg.svd(M, compute_uv=False)
    return s[..., -1] <= ZERO_RTOL * np.maximum(s[..., 0], 1e-300)


def check_servo(A: torch.Tensor, B: torch.Tensor, C: torch.Tensor, F: torch.Tensor) -> None:
    """The error system's assumptions, each refused with one :class:`PlantError` line naming the cause:
    no more tracked outputs than inputs (p <= m), no plant zero at an eigenvalue of F (there the
    error system cannot be stabilized), and (C, A) detectable (no unobservable mode of modulus >= 1).
    All episodes and modes at once; the first episode that fails is named."""
    An, Bn, Cn, Fn = (t.detach().cpu().numpy().astype(float) for t in (A, B, C, F))
    batch, n, m = Bn.shape
    p = Cn.shape[-2]
    if p > m:
        raise PlantError(f"cost.formulation: servo tracks each output with an input of its own, but the plant "
                         f"has p = {p} outputs and m = {m} inputs; track at most {m} outputs (reference.Cr and "
                         f"plant.C with {m} rows, leaving outputs {', '.join(f'y{i + 1}' for i in range(m, p))} "
                         "untracked), or use cost.formulation: lqt")
    eig_F, eig_A = np.linalg.eigvals(Fn), np.linalg.eigvals(An)      # (batch, q), (batch, n)
    shifted = lambda lam: An[:, None] - lam[..., None, None] * np.eye(n)  # noqa: E731  (batch, k, n, n)
    q = eig_F.shape[-1]
    rosenbrock = np.zeros((batch, q, n + p, n + m), dtype=complex)        # [A - lam I, B; C, 0]
    rosenbrock[..., :n, :n], rosenbrock[..., :n, n:], rosenbrock[..., n:, :n] = shifted(eig_F), Bn[:, None], Cn[:, None]
    zero = _rank_deficient(rosenbrock, n + p)                              # (batch, q)
    hidden = (np.abs(eig_A) >= 1 - 1e-12) & _rank_deficient(
        np.concatenate([shifted(eig_A), np.broadcast_to(Cn[:, None], (batch, n, p, n))], -2), n)   # (batch, n)
    bad = np.nonzero(zero.any(-1) | hidden.any(-1))[0]
    if not len(bad):
        return
    b = int(bad[0])
    own = lambda row: row.real if not np.iscomplex(row).any() else row  # noqa: E731  (eigvals of one matrix)
    if zero[b].any():
        lam = own(eig_F[b])[np.argmax(zero[b])]
        raise PlantError(f"plant: has a transmission zero at lambda = {lam:.6g}, an eigenvalue of the "
                         f"reference's F (episode {b}): the output cannot follow that mode, and the servo "
                         "error system cannot be stabilized; change the reference or the plant's outputs, "
                         "or use cost.formulation: lqt")
    lam = own(eig_A[b])[np.argmax(hidden[b])]
    raise PlantError(f"plant: (C, A) is not detectable (episode {b}): the mode lambda = {lam:.6g} "
                     f"(|lambda| = {abs(lam):.4g} >= 1) does not show in y, so no output feedback "
                     "can stabilize it; add an output that sees it")


def servo_controller(K: torch.Tensor, window: int, a: torch.Tensor, Cr: torch.Tensor):
    """The servo controller as one discrete state space ``s[k+1] = Ac s + Bc [y; w]``, ``u = Cc s``,
    for a batch: ``K (batch, m, (m + p) N)`` acting on ``zp = [vbar; ebar]``, ``a (batch, d)``,
    ``Cr (batch, p, q)``. Its state is ``[vbar (N m); ebar (N p); ubar (d m)]`` (newest first):
    ``v[k] = -K zp``, ``u[k] = v[k] - sum_j a_{d-j} u[k-j]`` and ``e[k] = y[k] - Cr w[k]``.
    Returns ``Ac (batch, S, S)``, ``Bc (batch, S, p + q)``, ``Cc (batch, m, S)`` (no feedthrough:
    u[k] depends on the past only)."""
    batch, m, nzp = K.shape
    N, p, d, q = window, Cr.shape[-2], a.shape[-1], Cr.shape[-1]
    if nzp != (m + p) * N:
        raise PlantError(f"controller: K has {nzp} columns but the servo window needs (m + p) N = {(m + p) * N}")
    like = dict(dtype=K.dtype, device=K.device)
    ou = N * (m + p)
    S = ou + d * m
    V = torch.zeros(batch, m, S, **like)
    V[:, :, :ou] = -K                                               # v[k] = V s
    U = V.clone()                                                   # u[k] = U s
    for j in range(1, d + 1):
        U[:, :, ou + (j - 1) * m:ou + j * m] -= a[:, d - j].reshape(batch, 1, 1) * torch.eye(m, **like)
    Ac, Bc = torch.zeros(batch, S, S, **like), torch.zeros(batch, S, p + q, **like)
    for offset, size, length, newest in ((0, m, N, V), (N * m, p, N, None), (ou, m, d, U)):
        if newest is not None:
            Ac[:, offset:offset + size] = newest
        Ac[:, offset + size:offset + length * size, offset:offset + (length - 1) * size] = \
            torch.eye((length - 1) * size, **like)                  # the older samples shift by one
    Bc[:, N * m:N * m + p, :p] = torch.eye(p, **like)               # e[k] = y[k] - Cr w[k]
    Bc[:, N * m:N * m + p, p:] = -Cr
    return Ac, Bc, U


def servo_state_names(window: int, ninputs: int, noutputs: int, degree: int) -> list[str]:
    """The names of :func:`servo_controller`'s state entries."""
    N, m, p, d = window, ninputs, noutputs, degree
    return ([f"v[k-{j + 1}][{i}]" for j in range(N) for i in range(m)]
            + [f"e[k-{j + 1}][{i}]" for j in range(N) for i in range(p)]
            + [f"u[k-{j + 1}][{i}]" for j in range(d) for i in range(m)])


# Steps of the reference over which its peak is taken (the growth test's scale, below).
PEAK_STEPS = 4096


@dataclass
class ServoParts:
    """What a servo problem keeps of the tracking problem it came from: the internal model, and the
    true plant and reference (for the closed loop around the true plant and the export; the
    learner never reads them)."""

    model: InternalModel
    plant: LinearPlant
    exo: Exosystem
    x0: torch.Tensor            # (batch, n), the true plant's initial state

    def select(self, idx) -> "ServoParts":
        """The episodes ``idx`` (an index tensor or a slice) of every per-episode tensor (a problem
        with a model: one seen only through reset/step keeps its episodes, see episodes.py)."""
        p, e = self.plant, self.exo
        plant = LinearPlant(p.A[idx], p.B[idx], p.C[idx])
        plant.sampling_period = p.sampling_period
        return ServoParts(InternalModel(self.model.a[idx], self.model.Cr[idx]), plant,
                          Exosystem(e.F[idx], e.w0[idx], e.Cr[idx]), self.x0[idx])


def carry_servo(source: TrackingProblem, target: TrackingProblem, idx) -> TrackingProblem:
    """Give ``target``, episodes ``idx`` of ``source`` as a problem of their own, the servo parts
    and growth test of those episodes (nothing where ``source`` is not a servo problem)."""
    if source.servo is not None:
        target.servo = source.servo.select(idx)
        target.growth_columns = source.growth_columns
        target.signal_scale = source.signal_scale[idx]
    return target


def no_reference(batch: int, p: int, like) -> Exosystem:
    """An exosystem with no state (q = 0): the error system is a regulation problem."""
    return Exosystem(torch.zeros(batch, 0, 0, **like), torch.zeros(batch, 0, **like), torch.zeros(batch, p, 0, **like))


def reference_peak(exo: Exosystem, steps: int = PEAK_STEPS) -> torch.Tensor:
    """``(batch,)`` max|r[k]| over the first ``steps`` steps of the reference."""
    w, peak = exo.w0, torch.zeros(exo.batch, dtype=exo.w0.dtype, device=exo.w0.device)
    for _ in range(steps):
        peak = torch.maximum(peak, exo.reference(w).abs().amax(-1))
        w = exo(w)
    return peak


def _growth_test(problem: TrackingProblem, exo: Exosystem) -> None:
    """The servo problem's growth test: its errors (ebar's columns of z) against the reference's peak."""
    N, m, p = problem.window, problem.plant.ninputs, problem.plant.noutputs
    problem.growth_columns = torch.arange(N * m, N * (m + p))
    problem.signal_scale = reference_peak(exo)


def servo_problem(plant: LinearPlant, exo: Exosystem, Q, R, gamma, window: int, x0=None,
                  batch: int | None = None) -> TrackingProblem:
    """The servo formulation of tracking ``exo`` with ``plant``: a :class:`TrackingProblem` whose plant
    is the error system (input v, output e) and which has no reference state, started where the
    true plant, at ``x0`` (rest when omitted), has run d steps of zero input. The problem carries
    ``servo`` (:class:`ServoParts`); its growth test measures the errors against the reference's
    peak (``growth_columns``, ``signal_scale``): the input v of a good gain is |K| times the
    errors, which is no sign of instability, while an unstable loop shows in e."""
    batch = batch or max(plant.batch, exo.batch)
    like = dict(dtype=plant.A.dtype, device=plant.A.device)
    A, B, C = (M.expand(batch, -1, -1) for M in (plant.A, plant.B, plant.C))
    F, Cr, w0 = exo.F.expand(batch, -1, -1), exo.Cr.expand(batch, -1, -1), exo.w0.expand(batch, -1)
    check_servo(A, B, C, F)
    model = InternalModel.of(F, Cr)
    x0 = torch.zeros(batch, plant.nstates, **like) if x0 is None else torch.as_tensor(x0, **like).expand(batch, -1)
    Ae, Be, Ce = error_system(A, B, C, model.a)
    s0, _ = error_initial_state(A, C, F, Cr, model.a, x0, w0)
    errors = LinearPlant(Ae, Be, Ce)
    errors.sampling_period = plant.sampling_period
    no_ref = no_reference(batch, plant.noutputs, like)
    problem = TrackingProblem(errors, no_ref, Q, R, gamma, window, s0, batch=batch, check=False)
    check_assumptions(problem.plant, problem.exo, problem.gamma, window, what="the servo error system's (Ce, Ae)")
    true_plant = LinearPlant(A, B, C)
    true_plant.sampling_period = plant.sampling_period
    problem.servo = ServoParts(model, true_plant, Exosystem(F, w0, Cr), x0)
    _growth_test(problem, Exosystem(F, w0, Cr))
    return problem


class InternalModelPlant:
    """A plant seen only through reset/step (a :class:`~.protocol.BlackBoxPlant`) as the servo
    formulation's learner sees it: input v, output e, computed exactly from what the plant takes
    and returns. ``step(v)`` applies ``u[k] = v[k] - sum_j a_{d-j} u[k-j]`` and returns
    ``e[k+1] = y[k+1] - Cr w[k+1]``, with the reference ``w`` run on this side; :meth:`reset` runs d
    steps of zero input after the plant's own reset, so that v and e obey the error system from
    the first sample the learner sees. ``save``/``restore`` exist where the plant has them.

    ``model``: the internal model, ``F (batch, q, q)`` and ``w0 (batch, q)`` the reference."""

    def __init__(self, inner, model: InternalModel, F: torch.Tensor, w0: torch.Tensor):
        self.inner, self.model, self.F, self.w0 = inner, model, F, w0
        self.batch, self.ninputs, self.noutputs = inner.batch, inner.ninputs, inner.noutputs
        self.name = getattr(inner, "name", "plant")
        like = dict(dtype=F.dtype, device=F.device)
        self.u = torch.zeros(self.batch, model.degree, self.ninputs, **like)        # u[k-1], ..., u[k-d]
        self.w = w0.clone()
        if callable(getattr(inner, "save", None)) and callable(getattr(inner, "restore", None)):
            self.save, self.restore = self._save, self._restore

    def _error(self, y: torch.Tensor) -> torch.Tensor:
        return y - (self.model.Cr @ self.w.unsqueeze(-1))[..., 0]

    def reset(self) -> torch.Tensor:
        y = self.inner.reset()
        self.u, self.w = torch.zeros_like(self.u), self.w0.clone()
        for _ in range(self.model.degree):
            y = self.inner.step(torch.zeros_like(self.u[:, 0]))
            self.w = (self.F @ self.w.unsqueeze(-1))[..., 0]
        return self._error(y)

    def step(self, v: torch.Tensor) -> torch.Tensor:
        d = self.model.degree
        a = self.model.a.to(v.dtype)
        u = v - sum(a[:, d - j].unsqueeze(-1) * self.u[:, j - 1] for j in range(1, d + 1))
        y = self.inner.step(u)
        self.u = torch.cat([u.unsqueeze(1), self.u[:, :-1]], 1)
        self.w = (self.F @ self.w.unsqueeze(-1))[..., 0]
        return self._error(y)

    def _save(self):
        return self.inner.save(), self.u.clone(), self.w.clone()

    def _restore(self, s) -> None:
        inner, u, w = s
        self.inner.restore(inner)
        self.u, self.w = u.clone(), w.clone()


def black_box_servo_problem(plant, exo: Exosystem, Q, R, gamma, window: int, batch: int) -> TrackingProblem:
    """The servo formulation of a plant seen only through reset/step (``plant`` a
    :class:`~.protocol.BlackBoxPlant`): its learner drives :class:`InternalModelPlant`."""
    from .protocol import BlackBoxPlant
    F, Cr, w0 = exo.F.expand(batch, -1, -1), exo.Cr.expand(batch, -1, -1), exo.w0.expand(batch, -1)
    model = InternalModel.of(F, Cr)
    errors = BlackBoxPlant(InternalModelPlant(plant, model, F, w0), dtype=plant.dtype, device=plant.device,
                           name=plant.name)
    like = dict(dtype=plant.dtype, device=plant.device)
    problem = TrackingProblem(errors, no_reference(batch, plant.noutputs, like), Q, R, gamma, window, batch=batch)
    problem.servo = ServoParts(model, None, Exosystem(F, w0, Cr), None)
    _growth_test(problem, Exosystem(F, w0, Cr))
    return problem
