# Load sweep (Fig. 9): the paper's experiment for Ro = 40, 41, ..., 60 ohm, 21 episodes in one batched run,
# 50 Hz reference with w0 = [0, 1] as the paper prints, Q 0.1, R 0.001, gamma 0.009, N = 2,
# beta = 4, 30 rows per iteration, eq. 47 probing, bias-free window_start schedule.
name: ro_sweep
seed: 0
device: cpu
plant:
  kind: ups_inverter
  Lf: 3.56e-3
  Cf: 9.92e-6
  r: 0.4
  Ro: [40.0, 41.0, 42.0, 43.0, 44.0, 45.0, 46.0, 47.0, 48.0, 49.0, 50.0, 51.0, 52.0, 53.0, 54.0, 55.0, 56.0, 57.0, 58.0, 59.0, 60.0]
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
