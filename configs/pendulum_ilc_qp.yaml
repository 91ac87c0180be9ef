# yaml-language-server: $schema=../docs/config.schema.json
# A nonlinear pendulum (issue 18) under ILC-QP on a wrong nonlinear model: each update
# solves eq. 45 on the model, y_n(u_k + du) = y_n(u_k) + e_k, by Newton steps on its
# linearisation along the trajectory it predicts (TrackingProblem.invert_nominal), with no
# extra plant trial (docs/nonlinear.md).
name: pendulum_ilc_qp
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
input_limits: [-20.0, 20.0]         # N m; reported for learning laws, not enforced
signals:
  outputs: [{name: angle, unit: rad}]
  inputs: [{name: tau, unit: N m}]
controller:
  kind: ilc_qp
  init: zeros
  max_iterations: 20
  tolerance: 1.0e-4
  norm: inf
