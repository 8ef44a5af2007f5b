# Actor-critic baseline (issue 5) on the paper's experiment (Dong et al. 2024, section 4): an MLP
# Q-function Q_theta(z) (tanh, 64 x 64) trained with Lightning on the multistep targets (eq. 28)
# of the same data stream as value_iteration (rollouts.collect, bias-free window_start schedule,
# N_j = 1 + floor(4 sqrt(j))), and a linear actor u = -K zp trained to minimize
# Q_theta(zp, -K zp). Gaussian probing of 0.5 (about the size of the actions K* takes), so that
# the network can see how Q depends on u at all; eq. 47's 0.001 hides it from it entirely.
# UPS inverter, Ro = 50 ohm, 50 Hz reference, Q 0.1, R 0.001, gamma 0.009, N = 2.
name: critic
seed: 0
device: cpu
plant:
  kind: ups_inverter
  Lf: 3.56e-3
  Cf: 9.92e-6
  r: 0.4
  Ro: 50.0
  T: 1.0e-4
reference:
  kind: sinusoid
  freq_hz: 50.0
  amplitude: 1.0
  phase: 0.0
cost: {Q: 0.1, R: 0.001, gamma: 0.009}
learner:
  method: critic
  window: 2
  beta: 4.0
  samples: 256
  max_iterations: 15
  exploration: {schedule: window_start, signal: gaussian, scale: 0.5}
  critic:
    hidden: [64, 64]
    activation: tanh
    linear_actor: true
    critic_lr: 3.0e-3
    actor_lr: 1.0e-3      # 3e-3 destabilized the loop here within 3 iterations (status diverged)
    epochs: 100
    actor_start: 0.5
    replay: 4
    val_fraction: 0.2
    gain_tol: 1.0e-4
    accelerator: cpu
