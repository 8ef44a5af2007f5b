# An open-loop unstable plant (eigenvalues 1.1 and 0.9) given as discrete state-space matrices,
# tracking a 5 Hz sinusoid sampled at 100 Hz. Value iteration needs no stabilizing initial gain:
# it starts from K = 0.
name: unstable
seed: 0
plant:
  kind: state_space
  A: [[1.1, 0.2], [0.0, 0.9]]
  B: [[0.0], [1.0]]
  C: [[1.0, 0.0]]
reference:
  kind: sinusoid
  freq_hz: 5.0
  amplitude: 1.0
  T: 0.01
cost: {Q: 1.0, R: 0.1, gamma: 0.8}
learner:
  window: 2
  beta: 4.0
  samples: 40
  max_iterations: 100
  tol: 1.0e-10
  exploration: {schedule: window_start, signal: gaussian, scale: 0.5}
evaluation: {steps: 500}
