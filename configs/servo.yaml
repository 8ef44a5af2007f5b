# The paper's inverter (Ro = 50 ohm, T = 1e-4 s, 50 Hz reference) under the internal-model (servo)
# formulation: the cost e'Qe + v'Rv of the error system at gamma 1, whose optimum tracks the
# sinusoid exactly (steady-state RMS(e)/RMS(r) at rounding level), unlike the discounted lqt
# optimum of configs/paper.yaml (0.89 at gamma 0.009). Everything else at its default: the window
# is the error system's observability index (n + d = 4), the rows per iteration 10 more than
# the 45 unknowns of H, gaussian probing at 5% of the reference.
name: servo
seed: 0
plant:
  kind: ups_inverter
  Ro: 50.0
  T: 1.0e-4
reference:
  kind: sinusoid
  freq_hz: 50.0
  amplitude: 1.0
cost: {Q: 0.1, R: 0.001, gamma: 1.0, formulation: servo}
