# The paper's experiment (Dong et al. 2024, section 4): single-phase UPS inverter, Ro = 50 ohm,
# 50 Hz reference with w0 = [0, 1] as the paper prints, Q 0.1, R 0.001, gamma 0.009, N = 2,
# beta = 4, 30 rows per iteration, eq. 47 probing, bias-free window_start schedule.
name: paper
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
  method: value_iteration
  window: 2
  beta: 4.0
  samples: 30
  max_iterations: 50
  tol: 1.0e-10
  exploration: {schedule: window_start, signal: paper, scale: 0.001}
