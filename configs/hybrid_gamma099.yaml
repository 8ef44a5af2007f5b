# The hybrid learner (issue 11) on the paper's experiment at gamma 0.99, where multistep value
# iteration from K = 0 needs about 90 iterations: value iteration until a data-side test shows
# that the running gain is admissible (its evaluated Q-kernel is positive semidefinite), then
# policy iteration from it. The inverter is open-loop stable, so K0 = 0 passes the test at once.
# Single-phase UPS inverter, Ro = 50 ohm, 50 Hz reference with w0 = [0, 1], Q 0.1, R 0.001,
# N = 2, beta = 4 (value-iteration steps), 30 rows per iteration, eq. 47 probing, window_start.
name: hybrid_gamma099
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
cost: {Q: 0.1, R: 0.001, gamma: 0.99}
learner:
  method: hybrid
  window: 2
  beta: 4.0
  samples: 30
  max_iterations: 50
  tol: 1.0e-10
  exploration: {schedule: window_start, signal: paper, scale: 0.001}
