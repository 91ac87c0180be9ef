"""MPC (paper eq. 19-24) against the closed-form unconstrained finite-horizon solution."""

import numpy as np

from ilctrack.experiment.runner import run_experiment
from tests.conftest import build, discretize, make_config, make_law


def batch_lq_policy(cfg):
    """u_k from the normal equations of the horizon-H problem, limits ignored:
    Y = Phi x + Gamma U, U = (Gamma' Q Gamma + R)^-1 Gamma' Q (r - Phi x)."""
    problem, _ = build(cfg)
    model, H = problem.nominal, cfg.controller.horizon
    Phi = np.vstack([model.C @ np.linalg.matrix_power(model.A, j) for j in range(1, H + 1)])
    Gamma = model.lifted(H)
    Q = np.kron(np.eye(H), cfg.controller.Q * np.eye(model.noutputs))
    R = np.kron(np.eye(H), cfg.controller.R * np.eye(model.ninputs))
    window = np.vstack([problem.reference, np.repeat(problem.reference[-1:], H, 0)])
    solve = np.linalg.solve(Gamma.T @ Q @ Gamma + R, Gamma.T @ Q)

    def policy(k, x):
        r = window[k : k + H].reshape(-1)
        return (solve @ (r - Phi @ x))[: model.ninputs]

    return policy


def closed_loop(cfg, policy):
    actual = discretize(cfg.plant, cfg.dt)
    x = cfg.initial_state()
    u, y = [], []
    for k in range(cfg.steps):
        u.append(policy(k, x))
        x = actual.A @ x + actual.B @ u[-1]
        y.append(actual.C @ x)
    return np.array(u), np.array(y)


def test_mpc_step_equals_the_closed_form_without_limits():
    cfg = make_config("mpc", "input_limits=null")
    problem, _ = build(cfg)
    mpc, reference = make_law(cfg).start()[0], batch_lq_policy(cfg)
    rng = np.random.default_rng(0)
    for k in (0, 17, 85, 99):  # 85 and 99 reach past the end: the held reference
        x = rng.normal(scale=0.3, size=4)
        np.testing.assert_allclose(mpc(k, x), reference(k, x), atol=1e-8)


def test_mpc_run_equals_the_closed_form_closed_loop_and_repeats_its_error():
    cfg = make_config("mpc", "controller.iterations=3")
    result = run_experiment(cfg)
    u, y = closed_loop(cfg, batch_lq_policy(cfg))
    assert np.abs(u).max() < 5  # the paper's limits are inactive
    for trial in range(3):
        np.testing.assert_allclose(result.inputs[trial], u, atol=1e-7)
        np.testing.assert_allclose(result.outputs[trial], y, atol=1e-7)
    # MPC does not learn: every repetition has the same error (paper section 4.1).
    np.testing.assert_allclose(result.error_history, result.error_history[0], rtol=1e-9)
    assert result.status == "completed" and result.plant_trials == 3
    assert result.error_history[0] > 0.1


def test_mpc_on_an_exact_model_with_long_horizon_tracks_closely():
    cfg = make_config(
        "mpc",
        "controller.iterations=1",
        "controller.horizon=40",
        "plant.A=[[0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 0]]",
    )
    result = run_experiment(cfg)
    u, y = closed_loop(cfg, batch_lq_policy(cfg))
    np.testing.assert_allclose(result.outputs[0], y, atol=1e-7)
    assert result.error_history[0] < 0.12 / 2  # much better than with the mismatch


def test_mpc_respects_active_input_limits():
    cfg = make_config("mpc", "controller.iterations=1", "input_limits=[-0.6, 0.4]")
    result = run_experiment(cfg)
    assert result.inputs.max() <= 0.4 + 1e-8 and result.inputs.min() >= -0.6 - 1e-8
    assert np.isclose(result.inputs.max(), 0.4, atol=1e-6)  # the limit is reached


def test_mpc_with_full_weight_matrices_and_osqp_backend_agrees_with_clarabel():
    a = make_config(
        "mpc",
        "controller.iterations=1",
        "controller.Q=[[10, 0], [0, 10]]",
        "controller.backend=cvxpy",
    )
    b = make_config(
        "mpc", "controller.iterations=1", "controller.solver=osqp", "controller.backend=cvxpy"
    )
    ra, rb = run_experiment(a), run_experiment(b)
    np.testing.assert_allclose(ra.inputs, rb.inputs, atol=1e-5)
