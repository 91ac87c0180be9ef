"""Constrained ILC (ilctrack.controllers.ilc_constrained): every trial inside the limits,
and the fixed point against an independent solve of the constrained optimum."""

import numpy as np
import pytest
import scipy.optimize
from conftest import build, discretize, shipped

from ilctrack.core.signals import lift
from ilctrack.experiment.runner import run_experiment
from ilctrack.results.metrics import Metrics


def box_least_squares(cfg) -> np.ndarray:
    """min ||r - G_actual u||_2 s.t. input_limits, by scipy's bounded least squares (no
    cvxpy, no iteration): the optimum the constrained ILC's fixed point must be."""
    G_a = discretize(cfg.plant, cfg.dt).lifted(cfg.steps)
    problem, _ = build(cfg)
    low, high = cfg.input_limits
    fit = scipy.optimize.lsq_linear(
        G_a, lift(problem.reference), bounds=(low, high), method="bvls", tol=1e-14
    )
    assert fit.success
    return fit.x


def test_constrained_ilc_converges_to_the_box_constrained_least_squares_optimum():
    # The paper's setup, G_actual = 0.8 G_nominal, limits [-0.9, 0.9] that bind: the fixed
    # point of the iteration is the box-constrained least-squares optimum of the ACTUAL
    # plant (see the module docstring), although the law only knows G_nominal.
    cfg = shipped("constrained", "controller.max_iterations=12")
    result = run_experiment(cfg)
    u_opt = box_least_squares(cfg)
    G_a = discretize(cfg.plant, cfg.dt).lifted(cfg.steps)
    e_opt = lift(result.reference) - G_a @ u_opt
    e = lift(result.reference - result.outputs[-1])
    # The error is well determined; the input is not (G has condition number 1.5e6: moving
    # u by 2e-3 changes ||e||^2 by 3e-9 relative, measured): compare e tightly, u loosely.
    assert np.abs(e - e_opt).max() < 1e-6
    assert (e @ e - e_opt @ e_opt) / (e_opt @ e_opt) < 1e-8
    assert np.abs(lift(result.inputs[-1]) - u_opt).max() < 1e-2  # 2.3e-3 measured
    assert result.error_history[-1] == pytest.approx(np.abs(e_opt).max(), rel=1e-4)
    assert 0.02 < result.error_history[-1] < result.error_history[0]  # the limit's best
    assert np.sum(np.abs(u_opt) > 0.9 - 1e-9) > 0  # the limits bind at the optimum
    assert result.status == "max_iterations"  # the tolerance is below what the limit allows


def test_with_an_input_weight_the_fixed_point_is_the_regularised_optimum():
    # G_actual = c G_nominal (c = 0.8): the fixed point minimises
    # ||r - G_actual u||^2 + c ||u||_S^2 over the box (module docstring)
    S = 1e-4
    cfg = shipped("constrained", f"controller.S={S}", "controller.max_iterations=12")
    result = run_experiment(cfg)
    G_a = discretize(cfg.plant, cfg.dt).lifted(cfg.steps)
    A = np.vstack([G_a, np.sqrt(0.8 * S) * np.eye(200)])
    b = np.concatenate([lift(result.reference), np.zeros(200)])
    fit = scipy.optimize.lsq_linear(A, b, bounds=(-0.9, 0.9), method="bvls", tol=1e-14)
    # the weight makes the optimum well determined: u itself agrees (5e-8 measured)
    assert np.abs(lift(result.inputs[-1]) - fit.x).max() < 1e-6


def test_every_trial_respects_the_limits_and_ilc_qp_leaves_them():
    constrained = run_experiment(shipped("constrained", "controller.max_iterations=5"))
    unconstrained = run_experiment(shipped("constrained_qp"))
    assert np.abs(constrained.inputs).max() <= 0.9
    m_c, m_u = Metrics.of(constrained), Metrics.of(unconstrained)
    assert m_c.limit_violation == 0 and m_c.inputs_within_limits
    assert m_u.limit_violation == pytest.approx(np.abs(unconstrained.inputs).max() - 0.9)
    assert m_u.limit_violation > 0.2 and unconstrained.status == "converged"


def test_rate_and_output_limits_hold_and_alpha_scales_the_step():
    cfg = shipped("constrained_rate", "controller.max_iterations=4")
    result = run_experiment(cfg)
    rate = np.abs(np.diff(result.inputs[1:], axis=1)).max()
    assert rate <= 0.2 + 1e-7
    assert np.abs(result.inputs).max() <= 0.9
    # the output bounds hold on the nominal model's prediction y_k + G du, which for
    # alpha = 1 is the next trial's output of the NOMINAL plant
    cfg1 = shipped("constrained_rate", "controller.max_iterations=1", "controller.alpha=1.0")
    one = run_experiment(cfg1)
    problem, _ = build(cfg1)
    G = problem.G.matrix
    predicted = lift(one.outputs[0]) + G @ (lift(one.inputs[1]) - lift(one.inputs[0]))
    assert predicted.max() <= 1.05 + 1e-6 and predicted.min() >= -2.05 - 1e-6
    # alpha = 0.8 moves 0.8 of the way
    half = run_experiment(shipped("constrained_rate", "controller.max_iterations=1"))
    full_step = one.inputs[1] - one.inputs[0]
    np.testing.assert_allclose(half.inputs[1] - half.inputs[0], 0.8 * full_step, atol=1e-6)


def test_an_empty_constraint_set_is_a_clear_status():
    cfg = shipped("constrained", "controller.output_limits=[5.0, 6.0]")
    result = run_experiment(cfg)
    assert result.status == "solver_failed" and result.solver_status == "infeasible"
    assert "ILC-constrained update 1" in result.message and "infeasible" in result.message
    assert len(result.error_history) == 1  # no trial from the failed solve


def test_the_problem_is_parametrised_once():
    from conftest import make_law

    # the cvxpy reference path (solver clarabel | osqp | scs)
    law = make_law(shipped("constrained_rate", "controller.solver=clarabel"))
    assert law._qp.is_dcp(dpp=True)
    assert {p.name() for p in law._qp.parameters()} == {"e", "u", "y"}


def test_a_constrained_config_without_any_constraint_is_refused():
    from ilctrack.config.load import ConfigError

    with pytest.raises(ConfigError, match="controller.kind: ilc_constrained needs a constraint"):
        shipped("constrained", "input_limits=null")
