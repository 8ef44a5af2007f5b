# The load step (the paper's "adaptive" claim, Fig. 9, carried further): the paper's inverter and
# cost (gamma 0.009), one physical trajectory with the bias-free bursts schedule (2N probed steps
# before each window's first action) and white probing of eq. 47's RMS (0.009 V: eq. 47 itself,
# sampled at the burst stride lead + N_j, aliases to slow tones and loses rank at some N_j).
# Ro steps 50 -> 40 ohm at 0.3 s; the controller is not told. It detects the change from the Bellman residual of its own
# running policy, re-learns by value iteration without a model, and settles on K*(40 ohm).
name: online
seed: 0
device: cpu
plant: {kind: ups_inverter, Lf: 3.56e-3, Cf: 9.92e-6, r: 0.4, Ro: 50.0, T: 1.0e-4}
reference: {kind: sinusoid, freq_hz: 50.0, amplitude: 1.0, phase: 0.0}
cost: {Q: 0.1, R: 0.001, gamma: 0.009}
learner:
  method: value_iteration
  window: 2
  beta: 4.0
  samples: 30
  max_iterations: 50
  tol: 1.0e-10
  exploration: {schedule: bursts, lead: 4, signal: gaussian, scale: 0.009}
online:
  plant_after: {Ro: 40.0}
  steps: 6000
  step_at: 3000
  threshold: 1.0e-6
  window: 20
