# yaml-language-server: $schema=../docs/config.schema.json
# FIR-filter ILC with a lead, model-free: u_{k+1}[t] = u_k[t] + sum_j taps[j] e_k[t + lead - j],
# here a D-type filter (8 e[t+2] - 8 e[t+1]) shifted two samples ahead, the standard fix for a
# plant whose response to an input appears late (the double integrator's first Markov
# parameter is small), with a 1 Hz Q-filter that keeps its inputs within input_limits. On the
# paper's setup it converges in 30 updates, where D-type ILC without the lead
# (configs/ilc_pd.yaml) needs hundreds. No model is used.
name: ilc_fir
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
  kind: ilc_fir
  init: dc
  taps: [8.0, -8.0]                 # lag 0 first: du[t] = 8 e[t+2] - 8 e[t+1]
  lead: 2                           # samples the window is shifted ahead
  q_filter: {cutoff_hz: 1.0}        # zero-phase Butterworth, order 2
  max_iterations: 100
  tolerance: 0.01
  norm: inf
