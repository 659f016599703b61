# Built-in default model: the linearised quadruple-tank process of Section 6
# (eq:Quad_tank_model, parameters of Johansson 2000 at the operating point),
# discretised by zero-order hold at Ts = 2 s when loaded.
name: quadruple_tank
quadruple_tank:
  A1: 28.0      # tank cross-sections, cm^2
  A2: 32.0
  A3: 28.0
  A4: 32.0
  T1: 63.0      # time constants, s
  T2: 91.0
  T3: 39.0
  T4: 56.0
  k1: 3.14      # pump constants
  k2: 3.29
  gamma1: 0.43  # valve ratios
  gamma2: 0.34
  kc: 0.5       # sensor gain
  Ts: 2.0       # sampling period, s
cost:
  Q: [[2, 0, 0, 0], [0, 2, 0, 0], [0, 0, 2, 0], [0, 0, 0, 2]]
  R: [[1, 0], [0, 1]]
  P: [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]]
bounds:
  u_min: [-1, -1]
  u_max: [1, 1]
  y_min: [-2, -2]
  y_max: [2, 2]
# Preset "authors" (the published code): x0 = [2, -2, -1, 2], d_k from k = 100.
# Use `scenario: paper` (or --scenario paper) for the text of Section 6.
scenario:
  name: authors
  x0: [2, -2, -1, 2]
  disturbance: {start: 100, amplitude: [3, -3], decay: 0.99}   # x+ = Ax + B(u + d)
