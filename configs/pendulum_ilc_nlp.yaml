# yaml-language-server: $schema=../docs/config.schema.json
# The nonlinear pendulum of pendulum_ilc_qp.yaml under two-step nonlinear ILC (ilc_nlp,
# Volckaert, Diehl, Swevers 2013): each update an estimation NLP fits an output correction
# alpha that makes the wrong nonlinear model reproduce the trial, then a control NLP finds
# the next input on the corrected model inside the input limits and an output limit
# (docs/nonlinear.md, section ilc_nlp).
name: pendulum_ilc_nlp
dt: 0.02                # s
duration: 3.0           # s, N = 150 steps
plant:                  # the ACTUAL pendulum: torque in, angle out
  kind: ode
  states: [theta, omega]
  inputs: [tau]
  parameters: {m: 1.2, l: 0.5, b: 0.12, g: 9.81}
  dynamics:             # dx/dt, one expression per state
    theta: omega
    omega: (tau - b*omega - m*g*l*sin(theta)) / (m*l**2)
  outputs:              # y, one expression per output
    angle: theta
nominal:                # the same equations, the mass and the damping wrong
  kind: ode
  states: [theta, omega]
  inputs: [tau]
  parameters: {m: 1.0, l: 0.5, b: 0.1, g: 9.81}
  dynamics:
    theta: omega
    omega: (tau - b*omega - m*g*l*sin(theta)) / (m*l**2)
  outputs:
    angle: theta
reference:              # swing out to 0.75 rad (43 degrees: sin(theta) is 9 % below theta) and back
  kind: waypoints
  points: [[0.0], [0.75], [0.75], [0.0]]
  times: [0.0, 1.0, 2.0, 3.0]
input_limits: [-4.5, 4.5]           # N m; ilc_nlp holds them (bounds of its control NLP)
signals:
  outputs: [{name: angle, unit: rad}]
  inputs: [{name: tau, unit: N m}]
controller:
  kind: ilc_nlp
  init: zeros
  w_du: 1.0e-6          # a little weight on the input change: the norm-optimal form, same fixed point
  output_limits: [-0.05, 0.76]   # rad, on the corrected prediction y_n(u) + alpha
  max_iterations: 20
  tolerance: 1.0e-4
  norm: inf
