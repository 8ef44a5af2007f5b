# The hybrid learner (issue 11) on an open-loop unstable third-order plant (eigenvalues 1.1, 0.7
# and 0.4) at gamma 0.99, from K = 0: policy iteration alone refuses this start (K = 0 does not
# stabilize the plant), value iteration needs about 80 iterations. The hybrid runs value
# iteration while the data-side test rejects the gain (the evaluated Q-kernel of K = 0 is
# indefinite), then policy iteration. A 5 Hz sinusoid sampled at 100 Hz; window 3 (the
# observability index), 55 rows per iteration (45 unknowns + 10).
name: hybrid_unstable
seed: 0
plant:
  kind: state_space
  A: [[1.1, 0.3, 0.0], [0.0, 0.7, 0.3], [0.0, 0.0, 0.4]]
  B: [[0.0], [0.0], [1.0]]
  C: [[1.0, 0.0, 0.0]]
reference:
  kind: sinusoid
  freq_hz: 5.0
  amplitude: 1.0
  T: 0.01
cost: {Q: 1.0, R: 0.1, gamma: 0.99}
learner:
  method: hybrid
  window: 3
  beta: 4.0
  samples: 55
  max_iterations: 100
  tol: 1.0e-10
  exploration: {schedule: window_start, signal: gaussian, scale: 0.5}
evaluation: {steps: 500}
