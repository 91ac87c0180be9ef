# yaml-language-server: $schema=../docs/config.schema.json
# ILC solved as a QP (paper section 3.3, eq. 26-31, Fig. 5), starting from collocation.
name: ilc_qp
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
controller:
  kind: ilc_qp
  init: dc
  max_iterations: 50
  tolerance: 0.01
  norm: inf
