# yaml-language-server: $schema=../docs/config.schema.json
# MPC on a nonlinear model (issue 18): the pendulum of pendulum_ilc_qp.yaml under MPC whose
# nominal model is the same equations with the mass and the damping wrong. Each step
# linearises the model along the previous step's prediction shifted by one and solves one
# condensed QP (successive linearisation, docs/nonlinear.md "MPC on a nonlinear model");
# backend: nlp solves the nonlinear program by IPOPT instead (the reference). MPC alone
# keeps a steady error (the wrong mass); every trial is the same.
name: pendulum_mpc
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
reference:              # swing out to 0.75 rad and back
  kind: waypoints
  points: [[0.0], [0.75], [0.75], [0.0]]
  times: [0.0, 1.0, 2.0, 3.0]
input_limits: [-5.0, 5.0]           # N m; enforced by the MPC (not reached here: the peak is 4.04)
signals:
  outputs: [{name: angle, unit: rad}]
  inputs: [{name: tau, unit: N m}]
controller:
  kind: mpc
  horizon: 20           # 0.4 s
  Q: 100.0
  R: 0.01
  iterations: 2         # MPC does not learn: every trial is the same
