"""Actor-critic baseline (``learner.method: critic``): an MLP Q-function trained with Lightning.

The paper rejects neural actor-critic schemes (its refs. 23, 39) in favour of the exact
quadratic Q-kernel; this learner measures that claim on the same data. Iteration j is the
kernel learner's iteration with the kernel replaced by networks:

  1. collect rows with :func:`.rollouts.collect` under the current gain, with the same
     probing and schedule and ``N_j = 1 + floor(beta sqrt(j))`` (eq. 30);
  2. targets (eq. 28): ``Y = sum_{i<N_j} gamma^i U[k+i] + gamma^N_j Q_j(zp_end, mu_j(zp_end))``
     with the previous critic ``Q_j`` and actor ``mu_j`` frozen (``Q_0 = 0``, like ``H^0 = 0``);
  3. one ``Trainer.fit``: the critic ``Q_theta(z)`` regresses ``Y`` while the actor ``mu_phi``
     minimizes ``Q_theta(zp, mu_phi(zp))`` over the rows' ``zp`` (critic weights detached there).

The actor is linear by default, ``mu(zp) = -K zp``, so its gain compares with K* directly; an MLP
actor is offered too, and then ``K`` is its linearization ``-d mu / d zp`` at ``zp = 0``, which is
also the gain used to collect data and to evaluate (the nonlinear actor enters only the targets).
``H`` is the critic's quadratic part ``H = 1/2 d^2 Q_theta / dz^2`` at ``z = 0`` (exact for a
quadratic Q; for a tanh MLP the local curvature at the origin). Both networks hold one set of
weights per episode (batched matmuls, no loop over episodes) and see inputs divided by
per-coordinate scales, the critic's output times a target scale; the scales follow each
iteration's data without changing the functions (the layers absorb them, as in PopArt). The
critic may fit the rows of the last ``replay`` iterations (targets recomputed; default 1, the
newest only, like the kernel learner). The actor trains only in the last ``1 - actor_start``
of each fit's epochs, on a critic that has fitted the new targets for a while. An episode
converges when ``max|K^(j+1) - K^j| <= gain_tol max|K^(j+1)|``; it is flagged ``diverged`` (and
frozen) when its rows grow past ``divergence_limit`` times the first rows' size, which is how a
destabilizing gain shows in the data.

Lightning: one fresh Trainer per iteration (CPU by default; ``accelerator: auto`` uses a GPU when
there is one), ``deterministic=True`` and seeding with ``L.seed_everything``, quiet (no progress
bar, no model summary, Lightning's info lines and performance hints muted), TensorBoard through
the Trainer's ``TensorBoardLogger`` once :meth:`CriticLearner.attach_run_dir` names the run
folder: ``train/*`` and ``val/*`` losses against optimizer updates, and per iteration
``iteration/gain_error`` (max|K - K*|), ``iteration/cost_ratio`` (J(K)/J(K*)), ``iteration/dH``
and ``iteration/dK``. K* is used for those logs only, never for learning.
"""

from __future__ import annotations

import contextlib
import logging
import math
import warnings
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import lightning as L
import torch
from torch import nn
from torch.utils.data import DataLoader, TensorDataset

from ..errors import ConfigError
from ..learning.base import IterationInfo, IterativeLearner, max_abs, max_abs_error, step_size
from ..learning.features import default_samples
from ..system.plant import batched_matvec
from ..system.evaluation import cost_horizon, cost_ratio, excited_windows
from ..system.problem import TrackingProblem
from ..learning.probing import Probing
from ..learning.lstsq import rank_cutoff
from ..learning.status import Status, message
from ..system.riccati import GroundTruth
from ..learning.rollouts import Transitions, collect, warm_up

__all__ = ["CriticSettings", "BatchedMLP", "ActorCritic", "CriticLearner", "ACTIVATIONS"]

ACTIVATIONS = {"tanh": nn.Tanh, "silu": nn.SiLU, "softplus": nn.Softplus}


@dataclass
class CriticSettings:
    """The shared data-stream settings (``beta``, ``samples``, ``max_iterations``, ``schedule``,
    ``restart``: window_start's behaviour starts afresh from x0 each iteration, as in
    value_iteration) and the networks': ``hidden``/``actor_hidden`` sizes, ``activation``,
    ``linear_actor``, Adam learning rates, ``epochs`` per iteration, ``actor_start`` (fraction of
    the epochs after which the actor trains too), ``batch_size`` (0: all rows), ``val_fraction``
    of the rows held out for validation, ``gain_tol``, ``replay`` (iterations of rows the critic
    fits, targets recomputed; 1: the newest only, like the kernel learner), ``divergence_limit``
    (max|z| growth over the first rows that flags the episode as diverged), ``accelerator``
    (cpu | auto), ``threads`` (torch's intra-op threads while fitting; 0: leave as is), ``seed``.
    The defaults are the config schema's (``run.build.critic_settings`` fills them from it)."""

    beta: float = 4.0
    samples: int | None = None          # None: features.default_samples of the problem
    max_iterations: int = 50
    schedule: str = "window_start"
    hidden: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    linear_actor: bool = True
    actor_hidden: tuple[int, ...] = (32,)
    critic_lr: float = 3e-3
    actor_lr: float = 1e-3
    epochs: int = 200
    actor_start: float = 0.5
    batch_size: int = 0
    val_fraction: float = 0.2
    gain_tol: float = 1e-4
    replay: int = 1
    divergence_limit: float = 1e6
    restart: bool = True
    accelerator: str = "cpu"
    threads: int = 1
    seed: int = 0
    rank_rtol: float | None = None


class BatchedMLP(nn.Module):
    """One MLP per episode, evaluated together: ``x (batch, rows, sizes[0])`` ->
    ``(batch, rows, sizes[-1])``. Layer i holds ``weight (batch, out, in)`` and ``bias (batch, out)``,
    initialized like ``nn.Linear``; ``zero_last`` starts the output at exactly zero."""

    def __init__(self, batch: int, sizes: list[int], activation: str, *, zero_last: bool = False):
        super().__init__()
        self.act = ACTIVATIONS[activation]()
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            bound = 1.0 / math.sqrt(fan_in)
            last = i == len(sizes) - 2
            scale = 0.0 if (last and zero_last) else 1.0
            weight = torch.empty(batch, fan_out, fan_in).uniform_(-bound, bound)
            self.weights.append(nn.Parameter(scale * weight))
            self.biases.append(nn.Parameter(scale * torch.empty(batch, fan_out).uniform_(-bound, bound)))

    def forward(self, x: torch.Tensor, detach: bool = False) -> torch.Tensor:
        """``detach``: use the weights as constants (gradients flow to ``x`` only)."""
        depth = len(self.weights)
        for i, (W, b) in enumerate(zip(self.weights, self.biases)):
            if detach:
                W, b = W.detach(), b.detach()
            x = torch.baddbmm(b.unsqueeze(1), x, W.transpose(1, 2))
            if i < depth - 1:
                x = self.act(x)
        return x


class ActorCritic(L.LightningModule):
    """Critic ``Q_theta(z) (batch, rows)`` for ``z (batch, rows, nzp + m)`` and actor
    ``mu_phi(zp) (batch, rows, m)``. A Lightning batch is ``(z, Y)`` with rows first:
    ``z (rows, batch, l)``, ``Y (rows, batch)``."""

    def __init__(self, episodes: int, nzp: int, ninputs: int, hidden: tuple = CriticSettings.hidden,
                 activation: str = CriticSettings.activation, linear_actor: bool = CriticSettings.linear_actor,
                 actor_hidden: tuple = CriticSettings.actor_hidden, critic_lr: float = CriticSettings.critic_lr,
                 actor_lr: float = CriticSettings.actor_lr, actor_start: float = CriticSettings.actor_start):
        super().__init__()
        self.save_hyperparameters()
        l = nzp + ninputs
        self.nzp = nzp
        self.critic = BatchedMLP(episodes, [l, *hidden, 1], activation)
        if linear_actor:
            self.gain_param = nn.Parameter(torch.zeros(episodes, ninputs, nzp))
            self.actor_net = None
        else:
            self.gain_param = None
            self.actor_net = BatchedMLP(episodes, [nzp, *actor_hidden, ninputs], activation, zero_last=True)
        # Set from each iteration's data (set_scales): inputs / z_scale, output * q_scale.
        self.register_buffer("z_scale", torch.ones(episodes, l))
        self.register_buffer("q_scale", torch.ones(episodes))
        self.register_buffer("scaled", torch.tensor(False))
        self.updates = 0                                         # optimizer steps, all fits together

    # -- the two networks ---------------------------------------------------------------------
    @torch.no_grad()
    def set_scales(self, z: torch.Tensor, Y: torch.Tensor) -> None:
        """Rescale to the data ``z (batch, rows, l)``, ``Y (batch, rows)`` (per-coordinate RMS, target
        RMS) without changing the functions: the first layers' input columns and the critic's last
        layer absorb the change (as in PopArt), so training goes on from where it was."""
        tiny = torch.finfo(z.dtype).tiny
        z_new = z.pow(2).mean(1).sqrt().clamp_min(tiny)
        q_new = Y.pow(2).mean(1).sqrt().clamp_min(tiny)
        if bool(self.scaled):        # the first call only sets the scales: the init is arbitrary
            self.critic.weights[0].mul_((z_new / self.z_scale).unsqueeze(1))
            if self.actor_net is not None:
                self.actor_net.weights[0].mul_((z_new / self.z_scale)[:, None, :self.nzp])
            ratio = self.q_scale / q_new
            self.critic.weights[-1].mul_(ratio.reshape(-1, 1, 1))
            self.critic.biases[-1].mul_(ratio.reshape(-1, 1))
        self.scaled.fill_(True)
        self.z_scale.copy_(z_new)
        self.q_scale.copy_(q_new)

    def forward(self, z: torch.Tensor, detach: bool = False) -> torch.Tensor:
        """``Q_theta(z)``: ``z (batch, rows, l)`` -> ``(batch, rows)``."""
        out = self.critic(z / self.z_scale.unsqueeze(1), detach=detach)[..., 0]
        return self.q_scale.unsqueeze(1) * out

    def act(self, zp: torch.Tensor) -> torch.Tensor:
        """``mu_phi(zp)``: ``zp (batch, rows, nzp)`` -> ``(batch, rows, m)``."""
        if self.actor_net is None:
            return -batched_matvec(self.gain_param, zp)
        return self.actor_net(zp / self.z_scale[:, None, :self.nzp])

    def actor_parameters(self):
        return [self.gain_param] if self.actor_net is None else list(self.actor_net.parameters())

    def gain(self) -> torch.Tensor:
        """``K (batch, m, nzp)``: the linear actor's gain, or ``-d mu/d zp`` at 0 (MLP actor)."""
        if self.actor_net is None:
            return self.gain_param.detach().clone()
        zero = self.z_scale.new_zeros(self.z_scale.shape[0], self.nzp)
        jac = torch.autograd.functional.jacobian(lambda v: self.act(v.unsqueeze(1))[:, 0], zero)
        b = torch.arange(zero.shape[0], device=zero.device)
        return -jac[b, :, b, :].detach()                       # diagonal blocks: episodes are independent

    def quadratic_part(self) -> torch.Tensor:
        """``H = 1/2 d^2 Q_theta / dz^2`` at ``z = 0`` -> ``(batch, l, l)``."""
        zero = torch.zeros_like(self.z_scale)
        hess = torch.autograd.functional.hessian(lambda v: self(v.unsqueeze(1)).sum(), zero)
        b = torch.arange(zero.shape[0], device=zero.device)
        H = 0.5 * hess[b, :, b, :].detach()
        return 0.5 * (H + H.transpose(-1, -2))

    # -- Lightning ----------------------------------------------------------------------------
    def losses(self, z: torch.Tensor, Y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per episode ``(batch,)``: the critic's scaled squared error and the actor's objective
        ``Q_theta(zp, mu(zp)) / q_scale`` (through constant critic weights)."""
        critic_loss = ((self(z) - Y) / self.q_scale.unsqueeze(1)).pow(2).mean(-1)
        zp = z[..., :self.nzp]
        z_act = torch.cat([zp, self.act(zp)], -1)
        actor_objective = (self(z_act, detach=True) / self.q_scale.unsqueeze(1)).mean(-1)
        return critic_loss, actor_objective

    def _shared_step(self, batch, stage: str) -> torch.Tensor:
        z, Y = (t.transpose(0, 1) for t in batch)              # rows first -> (batch, rows, ...)
        critic_loss, actor_objective = self.losses(z, Y)
        # The actor follows the critic only once the critic has fitted this iteration's targets
        # for a while (a zero gradient leaves Adam's actor state, hence the actor, untouched).
        trainer = self._trainer                                # None when called by hand
        epochs = (trainer.max_epochs or 0) if trainer is not None else 0
        actor_on = float(self.current_epoch >= self.hparams.actor_start * epochs)
        # Summed over episodes: disjoint weights and elementwise Adam keep the episodes independent.
        loss = critic_loss.sum() + actor_on * actor_objective.sum()
        if trainer is not None:    # "step": the x-axis, optimizer updates over all the fits
            self.log_dict({f"{stage}/critic_loss": critic_loss.mean(), f"{stage}/actor_objective":
                           actor_objective.mean(), "step": float(self.updates)}, batch_size=z.shape[1])
        return loss

    def training_step(self, batch, batch_idx):
        loss = self._shared_step(batch, "train")
        self.updates += 1
        return loss

    def validation_step(self, batch, batch_idx):
        return self._shared_step(batch, "val")

    def configure_optimizers(self):
        return torch.optim.Adam([
            {"params": list(self.critic.parameters()), "lr": self.hparams.critic_lr},
            {"params": self.actor_parameters(), "lr": self.hparams.actor_lr},
        ])


@contextlib.contextmanager
def _quiet_and_contained(threads: int = 0):
    """Mute Lightning's info lines and performance hints, and restore the process-wide
    determinism flags that ``Trainer(deterministic=True)`` sets, so other code is unaffected.
    ``threads`` > 0: torch's intra-op threads meanwhile (these matrices are tiny: on the 2-core
    machine under load one thread took 3.7 ms a step, two 50 ms)."""
    from lightning.fabric.utilities.warnings import PossibleUserWarning

    loggers = [logging.getLogger(n) for n in ("lightning.pytorch", "lightning.fabric", "lightning")]
    levels = [lg.level for lg in loggers]
    det = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled())
    bench = torch.backends.cudnn.benchmark
    num_threads = torch.get_num_threads()
    try:
        if threads > 0:
            torch.set_num_threads(threads)
        for lg in loggers:
            lg.setLevel(logging.WARNING)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=PossibleUserWarning)
            warnings.filterwarnings("ignore", message=".*LeafSpec.*is deprecated")
            yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)
        torch.use_deterministic_algorithms(det[0], warn_only=det[1])
        torch.backends.cudnn.benchmark = bench
        torch.set_num_threads(num_threads)


class CriticLearner(IterativeLearner):
    """Actor-critic value iteration on the kernel learner's data stream.

    The learner protocol of :class:`~torch_msql.learning.value_iteration.MultistepQLearner`
    (step, done, H, K, converged, failed, iterations, transitions, status, state_dict). Needs
    Lightning (imported when ``torch_msql.CriticLearner`` is first asked for).

    Parameters
    ----------
    problem : TrackingProblem
        The plant, reference, weights, discount and window, ``batch`` episodes.
    settings : CriticSettings
        The networks, their training and the data (the config's ``learner.critic`` section);
        ``samples=None`` is filled in with the default.
    probing : Probing
        The probing signal ``(batch, m)`` per step.
    K0 : torch.Tensor, optional
        ``(batch, m, nzp)`` or ``(m, nzp)``: the linear actor's initial gain (zeros when omitted).
    truth : GroundTruth, optional
        H*, K* (``K (batch, m, nzp)``), used for logging only, never for learning.

    Raises
    ------
    ConfigError
        ``K0`` given with an MLP actor (``linear_actor`` false).
    """

    name = "critic"

    def __init__(self, problem: TrackingProblem, settings: CriticSettings, probing: Probing,
                 K0: torch.Tensor | None = None, truth: GroundTruth | None = None):
        if settings.samples is None:
            settings = dataclasses.replace(settings, samples=default_samples(problem.nz))
        self.problem, self.settings, self.probing, self.truth = problem, settings, probing, truth
        batch, l, m = problem.batch, problem.nz, problem.plant.ninputs
        like = dict(dtype=problem.x0.dtype, device=problem.x0.device)
        L.seed_everything(settings.seed, verbose=False)
        self.module = ActorCritic(batch, problem.nzp, m, tuple(settings.hidden), settings.activation,
                                  settings.linear_actor, tuple(settings.actor_hidden),
                                  settings.critic_lr, settings.actor_lr, settings.actor_start).to(**like)
        if K0 is not None:
            if not settings.linear_actor:
                raise ConfigError("learner.initial_gain: needs learner.critic.linear_actor: true (an MLP "
                                  "actor has no gain to start from)")
            with torch.no_grad():
                self.module.gain_param.copy_(K0.to(**like).expand(batch, m, l - m))
        self.prev: ActorCritic | None = None                  # Q_j, mu_j of the targets
        self.K = self.module.gain()
        self.H = torch.zeros(batch, l, l, **like)
        self.iteration = 0
        self.converged = torch.zeros(batch, dtype=torch.bool, device=like["device"])
        self.failed = torch.zeros(batch, dtype=torch.bool, device=like["device"])
        self.iterations = torch.zeros(batch, dtype=torch.long)
        self.transitions = torch.zeros(batch, dtype=torch.long)
        self.last = None
        self.losses: list[dict] = []                           # per iteration: train/val losses
        self.state, self.k = warm_up(problem, problem.initial_state(), 0, probing)
        self.transitions += problem.window
        self.buffer: list[Transitions] = []                   # the last `replay` iterations' rows
        self.diverged = torch.zeros(batch, dtype=torch.bool, device=like["device"])
        self.data_scale = None                                 # max|z| of the first rows (batch,)
        self.tb_logger = None
        self._eval = None
        self.dK = None                                         # (batch,) gain change, last iteration

    # -- logging ------------------------------------------------------------------------------
    def attach_run_dir(self, run_dir: str | Path, tensorboard: bool = True) -> None:
        """Log through Lightning's TensorBoardLogger into ``run_dir/lightning``.

        Parameters
        ----------
        run_dir : str or Path
            The run folder.
        tensorboard : bool
            Log at all (False: no logger).
        """
        if tensorboard:
            from lightning.pytorch.loggers import TensorBoardLogger

            class RunLogger(TensorBoardLogger):
                """One event file for all the iterations' fits: a fit's end flushes, not closes."""

                def finalize(self, status: str) -> None:
                    if self._experiment is not None:
                        self.experiment.flush()

            self.tb_logger = RunLogger(save_dir=str(run_dir), name="lightning", version="",
                                       default_hp_metric=False)

    def _log_iteration(self, metrics: dict) -> None:
        if self.tb_logger is not None:
            self.tb_logger.log_metrics(metrics, step=self.iteration)

    def evaluation_windows(self):
        """Fixed consistent windows (seed + 1) and horizon for ``iteration/cost_ratio``.

        Returns
        -------
        state : LoopState
            16 windows per episode, ``x (batch, 16, n)``, ``w (batch, 16, q)``.
        horizon : int
            The steps of the discounted cost.
        """
        if self._eval is None:
            self._eval = (excited_windows(self.problem, 16, seed=self.settings.seed + 1),
                          cost_horizon(self.problem.gamma))
        return self._eval

    # -- one iteration ------------------------------------------------------------------------
    def targets(self, data: Transitions) -> torch.Tensor:
        """The targets of eq. 28 with the frozen previous critic and actor.

        Parameters
        ----------
        data : Transitions
            Rows: ``cost (batch, rows)``, ``zp_end (batch, rows, nzp)``, ``discount (batch,)``.

        Returns
        -------
        torch.Tensor
            ``Y (batch, rows)``.
        """
        Y = data.cost.clone()
        if self.prev is not None:
            with torch.no_grad():
                z_end = torch.cat([data.zp_end, self.prev.act(data.zp_end)], -1)
                Y = Y + data.discount.unsqueeze(-1) * self.prev(z_end)
        return Y

    def _split(self, rows: int, device) -> tuple[torch.Tensor, torch.Tensor, torch.Generator]:
        """Train and validation row indices, from a generator seeded by (seed, iteration)."""
        gen = torch.Generator().manual_seed(self.settings.seed * 100003 + self.iteration)
        order = torch.randperm(rows, generator=gen)
        n_val = min(rows - 1, int(round(self.settings.val_fraction * rows)))
        return order[n_val:].to(device), order[:n_val].to(device), gen

    def _trainer(self, steps_per_epoch: int) -> L.Trainer:
        s = self.settings
        precision = "64-true" if self.problem.x0.dtype == torch.float64 else "32-true"
        return L.Trainer(accelerator=s.accelerator, devices=1, max_epochs=s.epochs, precision=precision,
                         logger=self.tb_logger if self.tb_logger is not None else False,
                         deterministic=True, enable_progress_bar=False, enable_model_summary=False,
                         enable_checkpointing=False, num_sanity_val_steps=0,
                         log_every_n_steps=max(1, (s.epochs * steps_per_epoch) // 20),
                         check_val_every_n_epoch=max(1, s.epochs // 4))

    def fit(self, z: torch.Tensor, Y: torch.Tensor) -> dict:
        """One ``Trainer.fit`` of critic and actor on rows and their targets.

        Parameters
        ----------
        z : torch.Tensor
            ``(batch, rows, l)``: the rows.
        Y : torch.Tensor
            ``(batch, rows)``: their targets.

        Returns
        -------
        dict
            The per-episode critic losses ``(batch,)`` on the training rows before it
            (``train_before``) and on the training and validation rows after it (``train``,
            ``val``).
        """
        train_rows, val_rows, gen = self._split(z.shape[1], z.device)
        parts = {"train": (z[:, train_rows], Y[:, train_rows]), "val": (z[:, val_rows], Y[:, val_rows])}
        with torch.no_grad():
            before = self.module.losses(*parts["train"])[0]
        loaders = {}
        for stage, (zs, Ys) in parts.items():
            if zs.shape[1]:
                size = self.settings.batch_size or zs.shape[1]
                loaders[stage] = DataLoader(TensorDataset(zs.transpose(0, 1), Ys.transpose(0, 1)),
                                            batch_size=size, shuffle=stage == "train", generator=gen)
        with _quiet_and_contained(self.settings.threads):
            trainer = self._trainer(len(loaders["train"]))
            trainer.fit(self.module, train_dataloaders=loaders["train"], val_dataloaders=loaders.get("val"))
        self.module.to(z.device)
        with torch.no_grad():
            after = {stage: self.module.losses(*parts[stage])[0] for stage in loaders}
        return {"train_before": before, **after}

    def _snapshot(self) -> ActorCritic:
        """A frozen copy of the networks (a fresh module: a deepcopy would copy the Trainer too)."""
        like = dict(dtype=self.problem.x0.dtype, device=self.problem.x0.device)
        prev = ActorCritic(**self.module.hparams).to(**like)
        prev.load_state_dict(self.module.state_dict())
        return prev.requires_grad_(False).eval()

    def step(self) -> IterationInfo:
        """Collect under the current gain, build the targets, fit critic and actor, update.

        Returns
        -------
        IterationInfo
            ``N_j`` and, per episode ``(batch,)``, ``dH``, ``rank``, ``cond`` (of the rows) and
            ``active``.
        """
        s = self.settings
        N_j = step_size(s.beta, self.iteration)
        active = self.active.clone()
        if s.restart and s.schedule == "window_start" and self.iteration > 0:
            self.restart_behaviour()
        data, self.state, self.k = collect(s.schedule, self.problem, self.state, self.k, self.K,
                                           self.probing, s.samples, N_j)
        self.transitions += active.cpu().long() * data.steps
        self.buffer = (self.buffer + [data])[-s.replay:]
        z = torch.cat([d.z for d in self.buffer], 1)
        Y = torch.cat([self.targets(d) for d in self.buffer], 1)
        # Data-based guard (no model): a behaviour that has grown by orders of magnitude means the
        # gain destabilized the loop; stop that episode instead of fitting exploding targets.
        size = max_abs(data.z)
        self.data_scale = size if self.data_scale is None else self.data_scale
        self.diverged |= active & ~(size <= s.divergence_limit * self.data_scale)
        self.module.set_scales(z, Y)
        fit_losses = self.fit(z, Y)
        K_new, H_new = self.module.gain(), self.module.quadratic_part()
        finite = torch.isfinite(K_new).flatten(1).all(-1) & torch.isfinite(H_new).flatten(1).all(-1) \
            & torch.isfinite(fit_losses["train"]) & ~self.diverged
        dH, dK = max_abs_error(H_new, self.H), max_abs_error(K_new, self.K)
        self.dK = dK
        dH = torch.where(finite, dH, torch.full_like(dH, float("nan")))
        update = active & finite
        self.H = torch.where(update.reshape(-1, 1, 1), H_new, self.H)
        self.K = torch.where(update.reshape(-1, 1, 1), K_new, self.K)
        self.converged |= update & (dK <= s.gain_tol * max_abs(K_new))
        self.failed |= active & ~finite
        self.prev = self._snapshot()
        self.iterations += active.cpu().long()
        self.iteration += 1
        sv = torch.linalg.svdvals(data.z / data.z.abs().amax(1, keepdim=True).clamp_min(1e-300))
        rank = (sv > rank_cutoff(sv, data.z.shape[1], data.z.shape[2], s.rank_rtol)).sum(-1)
        cond = sv[..., 0] / sv[..., -1].clamp_min(torch.finfo(sv.dtype).tiny)
        self.losses.append({k: v.tolist() for k, v in fit_losses.items()})
        self._log_iteration(self._iteration_metrics(dH, dK, fit_losses))
        self.last = IterationInfo(self.iteration, N_j, dH, rank, cond, active)
        return self.last

    def _iteration_metrics(self, dH, dK, fit_losses) -> dict:
        metrics = {"iteration/dH": float(dH.nan_to_num(math.inf).max()), "iteration/dK": float(dK.max()),
                   "iteration/N_j": float(step_size(self.settings.beta, self.iteration - 1))}
        for stage, loss in fit_losses.items():
            metrics[f"iteration/{stage}_critic_loss"] = float(loss.max())
        if self.truth is not None and self.tb_logger is not None:
            state, horizon = self.evaluation_windows()
            metrics["iteration/gain_error"] = float((self.K - self.truth.K).abs().max())
            ratio = cost_ratio(self.problem, self.K, self.truth.K, state, horizon)
            metrics["iteration/cost_ratio"] = float(ratio.nan_to_num(math.inf).max())
        return metrics

    def status_details(self, verdict: torch.Tensor | None = None) -> list[dict]:
        """Per episode: the status (:meth:`status`, with ``verdict``), a one-line message and the
        numbers behind it.

        Returns
        -------
        list of dict
            ``batch`` records: ``status``, ``message``, ``iteration``, ``dK``.
        """
        s, out = self.settings, []
        for b, status in enumerate(self.status(verdict)):
            dK = float(self.dK[b]) if self.dK is not None else math.nan
            j = int(self.iterations[b])
            msg = {Status.OK: dict(detail=f"the gain changed by {dK:.2e} <= gain_tol max|K| in the last "
                                          "iteration"),
                   Status.NOT_CONVERGED: dict(detail=f"the gain still changed by {dK:.2e} (gain_tol "
                                                     f"{s.gain_tol:g})",
                                              advice="an MLP critic rarely settles, raise max_iterations or "
                                                     "read the cost, not this flag"),
                   Status.DIVERGED: dict(detail="the behaviour's signals grew past divergence_limit times "
                                                "their first size",
                                         advice="The actor's gain destabilized the loop (try a smaller "
                                                "actor_lr)"),
                   Status.NON_FINITE: dict(detail="the networks or their losses"),
                   Status.RANK_DEFICIENT: dict(detail="the rows span fewer than l directions",
                                               advice="More probing (learner.exploration.scale)")}[status]
            msg = message(status, **{"iteration": j, "detail": "", "advice": "", **msg})
            out.append({"status": status, "message": msg, "iteration": int(self.iterations[b]),
                        "dK": dK})
        return out

    def result_extras(self) -> dict:
        """result.json's ``critic`` entry.

        Returns
        -------
        dict
            ``{"critic": {...}}``: per iteration, the critic's scaled squared error ``(batch,)`` on
            its training rows before the fit and on its training and validation rows after it.
        """
        return {"critic": {"losses": self.losses, "optimizer_updates": self.module.updates,
                           "H": "1/2 Hessian of Q_theta at z = 0"}}

    # -- status -------------------------------------------------------------------------------
    def status_flags(self) -> dict:
        """What applies to each episode: diverged (see ``divergence_limit``), non_finite,
        rank_deficient (rows span fewer than l directions) or not_converged.

        Returns
        -------
        dict
            Status -> ``(batch,)`` bool.
        """
        rank = self.last.rank if self.last is not None else torch.full_like(self.iterations, self.problem.nz)
        lost = (rank < self.problem.nz).cpu() & ~self.converged.cpu()
        return {Status.DIVERGED: self.diverged, Status.NON_FINITE: self.failed,
                Status.RANK_DEFICIENT: lost, Status.NOT_CONVERGED: ~self.converged}

    # -- persistence --------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "module": self.module.state_dict(), "updates": self.module.updates,
            "prev": None if self.prev is None else self.prev.state_dict(),
            "H": self.H, **self.progress_state(), **self.behaviour_state(), "losses": self.losses,
            "buffer": [tuple(d) for d in self.buffer], "diverged": self.diverged, "data_scale": self.data_scale,
            "dK": self.dK,
        }

    def load_state_dict(self, sd: dict) -> None:
        self.module.load_state_dict(sd["module"])
        self.module.updates = int(sd["updates"])
        self.prev = None
        if sd["prev"] is not None:
            self.prev = self._snapshot()
            self.prev.load_state_dict(sd["prev"])
        self.H = sd["H"]
        self.load_progress(sd)
        self.load_behaviour(sd)
        self.losses = list(sd["losses"])
        self.buffer = [Transitions(*d) for d in sd["buffer"]]
        self.diverged, self.data_scale, self.dK = sd["diverged"], sd["data_scale"], sd["dK"]
