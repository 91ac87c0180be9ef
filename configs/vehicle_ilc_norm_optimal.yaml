# yaml-language-server: $schema=../docs/config.schema.json
# A wheeled vehicle (issue 18), kinematic unicycle: speed and steering (turn rate) in,
# position out, following the paper's circle (eq. 1-3: radius 1 m about (-1, 0), one lap in
# 10 s, at rest at both ends). The real vehicle's wheels are worn (it moves at 0.8 of the
# commanded speed, as the paper's plant does) and its steering turns 10 % more than
# commanded. The output is a point d ahead of the axle's centre: there the position has
# relative degree 1 in both inputs (d/dt of it is R(heading) [v; d k w]), so C_t B_t is
# invertible along every trajectory, which ILC-QP's inversion needs. The axle's centre as
# output is refused by ILC-QP: the turn rate reaches it only through the heading, a sample
# later (relative degree 2), and C_t B_t is singular (docs/nonlinear.md); norm-optimal ILC
# runs on it (configs/vehicle_ilc_norm_optimal.yaml).
# Norm-optimal ILC on the linearisation along the model's predicted trajectory.
# Measured (tests/test_nonlinear_examples.py): below 1e-3 m in 9 updates.
name: vehicle_ilc_norm_optimal
dt: 0.1                 # s, as the paper
duration: 10.0          # s, N = 100 steps
plant:                  # the ACTUAL vehicle
  kind: ode
  states: [px, py, heading]         # axle centre (m) and heading (rad)
  inputs: [speed, steer]            # commanded speed (m/s) and turn rate (rad/s)
  parameters: {speed_gain: 0.8, steer_gain: 1.1, d: 0.2}
  dynamics:
    px: speed_gain*speed*cos(heading)
    py: speed_gain*speed*sin(heading)
    heading: steer_gain*steer
  outputs:                          # the point d ahead of the axle centre
    x: px + d*cos(heading)
    y: py + d*sin(heading)
nominal:                # the model: speed and steering as commanded
  kind: ode
  states: [px, py, heading]
  inputs: [speed, steer]
  parameters: {speed_gain: 1.0, steer_gain: 1.0, d: 0.2}
  dynamics:
    px: speed_gain*speed*cos(heading)
    py: speed_gain*speed*sin(heading)
    heading: steer_gain*steer
  outputs:
    x: px + d*cos(heading)
    y: py + d*sin(heading)
x0: [0.0, -0.2, 1.5707963267948966]  # heading north, the look-ahead point at the circle's start (0, 0)
reference: {kind: paper_circle}     # eq. 1-3, counter-clockwise from (0, 0)
input_limits: [0.0, 5.0]            # forward and turning left (the circle is counter-clockwise):
                                    # bounds the collocation plan, which would otherwise reverse;
                                    # reported for learning laws, not enforced
collocation:            # trial 0: the collocation NLP on the nominal vehicle (paper eq. 25),
  waypoints:            # through the circle's own points at each eighth of the lap
    - {fraction: 0.125, position: [-0.036224, 0.266713]}
    - {fraction: 0.25, position: [-0.444430, 0.831470]}
    - {fraction: 0.375, position: [-1.405241, 0.914210]}
    - {fraction: 0.5, position: [-2.0, 0.0]}
    - {fraction: 0.625, position: [-1.405241, -0.914210]}
    - {fraction: 0.75, position: [-0.444430, -0.831470]}
    - {fraction: 0.875, position: [-0.036224, -0.266713]}
  terminal_state: [0.0, -0.2, 7.853981633974483]  # back at the start, one turn later (pi/2 + 2 pi)
signals:
  outputs: [{name: x, unit: m}, {name: y, unit: m}]
  inputs: [{name: speed, unit: m/s}, {name: steer, unit: rad/s}]
  planar: true
controller:
  kind: ilc_norm_optimal
  Q: 1.0
  R: 1.0e-6
  init: dc
  max_iterations: 20
  tolerance: 1.0e-3
  norm: inf
