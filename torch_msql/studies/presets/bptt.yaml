# Differentiable-simulation baseline (issue 5) on the paper's experiment (Dong et al. 2024,
# section 4): gradient descent (L-BFGS) on the gain K of u = -K zp through the torch plant, on
# the discounted cost of 64 rollouts from excited initial windows. It knows the model: an upper
# reference, not a competitor on data. UPS inverter, Ro = 50 ohm, 50 Hz reference, Q 0.1,
# R 0.001, gamma 0.009, N = 2.
name: bptt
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
  method: bptt
  window: 2
  max_iterations: 50
  bptt:
    optimizer: lbfgs
    horizon: 0            # 0: T with gamma^T <= 1e-12 (6 steps here)
    windows: 64
    evaluations_per_step: 20
    tol: 1.0e-9
