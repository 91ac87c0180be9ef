# yaml-language-server: $schema=../docs/config.schema.json
# ILC-QP under every kind of disturbance: measurement noise, a repeating output
# disturbance (learned away), a trial-varying input disturbance and initial-state variation.
name: disturbed
dt: 0.1                 # s
duration: 10.0          # s, N = duration / dt = 100 steps
plant:                  # the ACTUAL system (paper eq. 10): moves at 0.8 of the model's velocity
  A: [[0, 0.8, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0.8], [0, 0, 0, 0]]
  B: [[0, 0], [1, 0], [0, 0], [0, 1]]
  C: [[1, 0, 0, 0], [0, 0, 1, 0]]
nominal:                # the model the controller believes (paper eq. 7-9)
  A: [[0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 0]]
  B: [[0, 0], [1, 0], [0, 0], [0, 1]]
  C: [[1, 0, 0, 0], [0, 0, 1, 0]]
x0: [0, 0, 0, 0]
reference: {kind: paper_circle}     # eq. 1-3, sampled at t = dt, 2dt, ..., N dt
input_limits: [-5.0, 5.0]           # m/s^2, both axes (the paper gives no value)
collocation:                        # direct collocation, paper eq. 25: outputs at N/4, N/2, 3N/4
  waypoints:
    - {fraction: 0.25, position: [-1.0, 1.0]}
    - {fraction: 0.5, position: [-2.0, 0.0]}
    - {fraction: 0.75, position: [-1.0, -1.0]}   # the text prints (1, -1) once; eq. 25 says (-1, -1)
signals:                            # names and units for plots; the outputs are a planar position
  outputs: [{name: x, unit: m}, {name: y, unit: m}]
  inputs: [{name: a_x, unit: m/s^2}, {name: a_y, unit: m/s^2}]
  planar: true
disturbance:                        # on the actual plant only; seeded by `seed`
  measurement_noise: {sigma: [0.002, 0.002]}   # m, per output
  repeating: {at: output, kind: sinusoid, amplitude: [0.02, 0.01], frequency_hz: 0.3}
  trial_varying: {at: input, sigma: 0.01}     # m/s^2, fresh each trial
  initial_state: {sigma: [0.001, 0.0, 0.001, 0.0]}
seed: 7
controller:
  kind: ilc_qp
  init: dc
  max_iterations: 20
  tolerance: 0.001
  norm: inf
