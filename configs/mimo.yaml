# A MIMO plant: 4 states, 2 inputs, 2 outputs (pN = n with N = 2), tracking the two components
# of one rotating reference generator (y1 follows a sine, y2 the cosine), generic
# state_space / exosystem forms.
name: mimo
seed: 0
plant:
  kind: state_space
  A: [[0.9, 0.3, 0.0, 0.1],
      [-0.3, 0.9, 0.1, 0.0],
      [0.0, 0.0, 0.8, 0.4],
      [0.05, 0.0, -0.4, 0.8]]
  B: [[1.0, 0.0], [0.0, 0.5], [0.3, 1.0], [0.0, 0.2]]
  C: [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]]
reference:
  kind: exosystem
  F: [[0.998026728428272, 0.0627905195293134], [-0.0627905195293134, 0.998026728428272]]
  w0: [0.0, 1.0]
  Cr: [[1.0, 0.0], [0.0, 1.0]]
cost: {Q: [[1.0, 0.0], [0.0, 2.0]], R: [[0.1, 0.0], [0.0, 0.1]], gamma: 0.7}
learner:
  window: 2
  beta: 4.0
  samples: 90
  max_iterations: 100
  tol: 1.0e-10
  exploration: {schedule: window_start, signal: gaussian, scale: 0.5}
evaluation: {steps: 500}
