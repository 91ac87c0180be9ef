# yaml-language-server: $schema=../docs/config.schema.json
# A two-link planar arm in a vertical plane (issue 18): joint torques in, joint angles out,
# gravity, Coriolis terms, viscous and Coulomb-like (tanh) friction; point masses at the
# link ends. The payload at the tip is 30 % heavier than the model says (m2 1.3 against
# 1.0 kg) and the friction is wrong (b 0.3 against 0.2, Coulomb 0.25 against 0.1 N m).
# As on an industrial robot, each joint runs under its PD servo (kp, kd: the controller's
# gains, so the model knows them) holding the hanging pose, and ILC learns the feedforward
# torque tau added to it (Norrloef and Gunnarsson 2002). Without the servo the hanging
# arm's lightly damped swings sit inside the move's band and the payload shifts them:
# the local criterion is 18.5 and a 1 rad move does not converge (docs/nonlinear.md).
# MPC alone on the wrong nonlinear model: each step linearises the nominal arm along the
# previous step's prediction (successive linearisation, one condensed QP a step) and adds
# its torque to the servo's. It does not learn: the same error every trial.
# Measured (tests/test_nonlinear_examples.py): 0.0046 rad every trial, a steady error.
name: arm_mpc
dt: 0.01                # s
duration: 2.0           # s, N = 200 steps
plant:                  # the ACTUAL arm
  kind: ode
  states: [q1, q2, w1, w2]          # joint angles (rad, from the horizontal) and rates
  inputs: [tau1, tau2]              # joint torques, N m
  parameters: {m1: 1.0, m2: 1.3, l1: 0.5, l2: 0.4, g: 9.81, b: 0.3, fc: 0.25, v0: 0.05,
               kp1: 30, kd1: 8, kp2: 12, kd2: 2, qh: -1.5707963267948966}
  substeps: 10                      # RK4 substeps of 1 ms (the default, from |df/dx| at x0, is 271)
  definitions:                      # M(q) qdd = tau + servo(q, w) - c(q, w) - gravity(q) - friction(w)
    M11: (m1 + m2)*l1**2 + m2*l2**2 + 2*m2*l1*l2*cos(q2)
    M12: m2*l2**2 + m2*l1*l2*cos(q2)
    M22: m2*l2**2
    hc: m2*l1*l2*sin(q2)
    r1: tau1 - kp1*(q1 - qh) - kd1*w1 + hc*(2*w1*w2 + w2**2) - (m1 + m2)*g*l1*cos(q1) - m2*g*l2*cos(q1 + q2) - b*w1 - fc*tanh(w1/v0)
    r2: tau2 - kp2*q2 - kd2*w2 - hc*w1**2 - m2*g*l2*cos(q1 + q2) - b*w2 - fc*tanh(w2/v0)
    det: M11*M22 - M12**2
  dynamics:
    q1: w1
    q2: w2
    w1: (M22*r1 - M12*r2) / det
    w2: (M11*r2 - M12*r1) / det
  outputs:
    joint1: q1
    joint2: q2
nominal:                # the model: payload m2 = 1.0 (30 % light), friction b 0.2, fc 0.1; the same servo
  kind: ode
  states: [q1, q2, w1, w2]
  inputs: [tau1, tau2]
  substeps: 10
  parameters: {m1: 1.0, m2: 1.0, l1: 0.5, l2: 0.4, g: 9.81, b: 0.2, fc: 0.1, v0: 0.05,
               kp1: 30, kd1: 8, kp2: 12, kd2: 2, qh: -1.5707963267948966}
  definitions:
    M11: (m1 + m2)*l1**2 + m2*l2**2 + 2*m2*l1*l2*cos(q2)
    M12: m2*l2**2 + m2*l1*l2*cos(q2)
    M22: m2*l2**2
    hc: m2*l1*l2*sin(q2)
    r1: tau1 - kp1*(q1 - qh) - kd1*w1 + hc*(2*w1*w2 + w2**2) - (m1 + m2)*g*l1*cos(q1) - m2*g*l2*cos(q1 + q2) - b*w1 - fc*tanh(w1/v0)
    r2: tau2 - kp2*q2 - kd2*w2 - hc*w1**2 - m2*g*l2*cos(q1 + q2) - b*w2 - fc*tanh(w2/v0)
    det: M11*M22 - M12**2
  dynamics:
    q1: w1
    q2: w2
    w1: (M22*r1 - M12*r2) / det
    w2: (M11*r2 - M12*r1) / det
  outputs:
    joint1: q1
    joint2: q2
x0: [-1.5707963267948966, 0, 0, 0]  # hanging straight down, at rest
reference:              # shoulder up 1 rad (57 degrees) and the elbow 0.8 rad, hold, back (minimum jerk)
  kind: waypoints
  points: [[-1.5707963267948966, 0.0], [-0.5707963267948966, 0.8], [-0.5707963267948966, 0.8], [-1.5707963267948966, 0.0]]
  times: [0.0, 0.7, 1.3, 2.0]
input_limits: [-150.0, 150.0]       # N m feedforward; reported for learning laws, not enforced
signals:
  outputs: [{name: shoulder, unit: rad}, {name: elbow, unit: rad}]
  inputs: [{name: tau1, unit: N m}, {name: tau2, unit: N m}]
controller:
  kind: mpc
  horizon: 20           # 0.2 s
  Q: 1000.0
  R: 0.001
  iterations: 2         # MPC does not learn: every trial is the same
