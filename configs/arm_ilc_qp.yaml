# yaml-language-server: $schema=../docs/config.schema.json
# A two-link planar arm in a vertical plane (issue 18): joint torques in, joint angles out,
# gravity, viscous and Coulomb-like (tanh) friction. Point masses at the link ends; the
# payload at the tip is 30 % heavier than the model says and the friction is wrong.
# ILC-QP inverts the nonlinear nominal model by Newton steps on its linearisation
# (docs/nonlinear.md). Larger moves are harder: this mismatch changes the arm's hanging
# frequencies, and check-contraction's local figure is 18.5 in the 2-norm (spectral radius
# 0.29): the error may grow before it falls; a 0.5 rad move does not reach 1e-3 rad in 12
# updates.
name: arm_ilc_qp
dt: 0.01                # s
duration: 2.0           # s, N = 200 steps
plant:                  # the ACTUAL arm
  kind: ode
  states: [q1, q2, w1, w2]          # joint angles (rad, from the horizontal) and rates
  inputs: [tau1, tau2]              # joint torques, N m
  parameters: {m1: 1.0, m2: 1.3, l1: 0.5, l2: 0.4, g: 9.81, b: 0.3, fc: 0.25, v0: 0.05}
  definitions:                      # M(q) qdd = tau - c(q, w) - gravity(q) - friction(w)
    M11: (m1 + m2)*l1**2 + m2*l2**2 + 2*m2*l1*l2*cos(q2)
    M12: m2*l2**2 + m2*l1*l2*cos(q2)
    M22: m2*l2**2
    hc: m2*l1*l2*sin(q2)
    r1: tau1 + hc*(2*w1*w2 + w2**2) - (m1 + m2)*g*l1*cos(q1) - m2*g*l2*cos(q1 + q2) - b*w1 - fc*tanh(w1/v0)
    r2: tau2 - hc*w1**2 - m2*g*l2*cos(q1 + q2) - b*w2 - fc*tanh(w2/v0)
    det: M11*M22 - M12**2
  dynamics:
    q1: w1
    q2: w2
    w1: (M22*r1 - M12*r2) / det
    w2: (M11*r2 - M12*r1) / det
  outputs:
    joint1: q1
    joint2: q2
nominal:                # the model: payload m2 = 1.0 (30 % light), friction b 0.2, fc 0.1
  kind: ode
  states: [q1, q2, w1, w2]
  inputs: [tau1, tau2]
  parameters: {m1: 1.0, m2: 1.0, l1: 0.5, l2: 0.4, g: 9.81, b: 0.2, fc: 0.1, v0: 0.05}
  definitions:
    M11: (m1 + m2)*l1**2 + m2*l2**2 + 2*m2*l1*l2*cos(q2)
    M12: m2*l2**2 + m2*l1*l2*cos(q2)
    M22: m2*l2**2
    hc: m2*l1*l2*sin(q2)
    r1: tau1 + hc*(2*w1*w2 + w2**2) - (m1 + m2)*g*l1*cos(q1) - m2*g*l2*cos(q1 + q2) - b*w1 - fc*tanh(w1/v0)
    r2: tau2 - hc*w1**2 - m2*g*l2*cos(q1 + q2) - b*w2 - fc*tanh(w2/v0)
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
reference:              # shoulder up by 0.2 rad and the elbow bent by 0.16 rad, then back
  kind: waypoints
  points: [[-1.5707963267948966, 0.0], [-1.3707963267948966, 0.16], [-1.3707963267948966, 0.16], [-1.5707963267948966, 0.0]]
  times: [0.0, 0.7, 1.3, 2.0]
input_limits: [-40.0, 40.0]         # N m; reported for learning laws, not enforced
signals:
  outputs: [{name: shoulder, unit: rad}, {name: elbow, unit: rad}]
  inputs: [{name: tau1, unit: N m}, {name: tau2, unit: N m}]
controller:
  kind: ilc_qp
  init: zeros
  max_iterations: 10
  tolerance: 1.0e-3
  norm: inf
