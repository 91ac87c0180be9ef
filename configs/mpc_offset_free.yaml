# yaml-language-server: $schema=../docs/config.schema.json
# Offset-free MPC on the paper's setup: the nominal model augmented with a constant input
# disturbance, a Kalman filter on it, and steady-state targets at every step.
name: mpc_offset_free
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
controller:
  kind: mpc_offset_free
  horizon: 20
  iterations: 10
  Q: 10.0
  R: 0.1                        # on u - u_s, the distance from the steady-state target
  tolerance: 0.01
  norm: inf
  disturbance_model: input      # B_d = B (an output model is not detectable on an integrator)
  observer:
    process_noise: 1.0e-4
    measurement_noise: 1.0e-4
  disturbance_noise: 1.0e-2     # W_d: how fast the disturbance estimate moves (README: its trade-off)
