# yaml-language-server: $schema=../docs/config.schema.json
# Model-free ILC with the safeguarded Barzilai-Borwein step: no ||e||_2 above the first
# trial's, first step scaled to the plant; three plant trials per update.
name: ilc_mf_safeguarded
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
  solver: clarabel   # ILC-MF's count is chaotic in rounding: 131 updates, 394 trials from this plan (ilctrack/paper/configs.py)
signals:                            # names and units for plots; the outputs are a planar position
  outputs: [{name: x, unit: m}, {name: y, unit: m}]
  inputs: [{name: a_x, unit: m/s^2}, {name: a_y, unit: m/s^2}]
  planar: true
controller:
  kind: ilc_mf
  init: dc
  max_iterations: 300
  tolerance: 0.01
  norm: inf
  step: bb_safeguarded
  memory: 20
