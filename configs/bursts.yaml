# One physical trajectory (a real inverter cannot be reset): the paper's experiment under the
# bias-free bursts schedule. Per least-squares row: `lead` probed steps, the probed first action,
# then N_j - 1 steps of the policy alone. lead 2N (= 4) also excites the state at each window
# start (lead N loses rank once the policy tracks well); white probing of eq. 47's RMS (eq. 47
# itself aliases at the burst stride). The guard stops learning and falls back to the last gain
# that ran a whole iteration within |y| <= factor x the reference amplitude; result.json: guard.
# The four gammas of the report's table run as four episodes.
name: bursts
seed: 0
device: cpu
plant: {kind: ups_inverter, Lf: 3.56e-3, Cf: 9.92e-6, r: 0.4, Ro: 50.0, T: 1.0e-4}
reference: {kind: sinusoid, freq_hz: 50.0, amplitude: 1.0, phase: 0.0}
cost: {Q: 0.1, R: 0.001, gamma: [0.009, 0.5, 0.9, 0.99]}
learner:
  method: value_iteration
  window: 2
  beta: 4.0
  samples: 30
  max_iterations: 60
  tol: 1.0e-10
  exploration: {schedule: bursts, lead: 4, signal: gaussian, scale: 0.009}
  guard: {max_output: null, factor: 10.0}
