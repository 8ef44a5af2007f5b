# The paper's experiment (Dong et al. 2024, section 4) at gamma 0.9 instead of 0.009, the regime
# where multistep matters (SPEC section 6): single-phase UPS inverter, Ro = 50 ohm, 50 Hz
# reference with w0 = [0, 1], Q 0.1, R 0.001, N = 2, beta = 4, 30 rows per iteration, eq. 47
# probing, bias-free window_start schedule. Issue 5's comparison runs it beside critic and bptt.
name: paper_gamma09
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
cost: {Q: 0.1, R: 0.001, gamma: 0.9}
learner:
  method: value_iteration
  window: 2
  beta: 4.0
  samples: 30
  max_iterations: 50
  tol: 1.0e-10
  exploration: {schedule: window_start, signal: paper, scale: 0.001}
