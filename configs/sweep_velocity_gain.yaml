# The paper's plant family (eq. 10) with the velocity gain g of both axes swept: the
# actual plant is g times the nominal model, so eq. 47's operator is (1 - g) I and
# ILC-QP converges exactly for g in (0, 2). ILC-PD (Arimoto, D-type, configs/ilc_pd.yaml)
# shows both ways a criterion and the iteration part: a 2-norm above 1 that still
# converges, and a spectral radius below 1 whose error grows first.
# Run: ilctrack sweep configs/sweep_velocity_gain.yaml   (see README, "Sweeps")
base: configs/ilc_qp.yaml
axes:
  plant.A.0.1: {linspace: [0.1, 2.5, 49], label: velocity gain}   # of the x axis
  plant.A.2.3: {same_as: plant.A.0.1}          # and of the y axis
  controller:                                  # whole controllers, each with its own fields
    - {kind: ilc_qp, init: dc, max_iterations: 200, tolerance: 0.01, norm: inf}
    - {kind: ilc_pd, init: dc, kp: 0.0, kd: 5.0, max_iterations: 1000, tolerance: 0.01, norm: inf}
random: {draws: 0, seed: 1}
