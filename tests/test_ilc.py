"""ILC-QP, ILC-LQR and model-free ILC against independent computations (eq. 26-43)."""

import numpy as np
import pytest
import scipy.linalg

from ilctrack.controllers.ilc_lqr import lqr_gain
from ilctrack.core.collocation import direct_collocation
from ilctrack.core.numerics import weight_matrix
from ilctrack.core.signals import error_norm, lift, unlift
from ilctrack.experiment.runner import run_experiment
from tests.conftest import (
    build,
    discretize,
    make_config,
    make_law,
    one_update,
    random_plant,
    velocity_gain_plant,
)


def lifted_setup(cfg):
    """G_actual, d_actual, the reference and trial 0's input, computed apart from the runner."""
    N = cfg.steps
    actual = discretize(cfg.plant, cfg.dt)
    problem, _ = build(cfg)
    u0 = (
        direct_collocation(problem, problem.collocation)[0]
        if cfg.controller.init == "dc"
        else (np.zeros((N, actual.ninputs)))
    )
    d = lift(actual.free_response(cfg.initial_state(), N))
    return actual.lifted(N), d, lift(problem.reference), lift(u0), problem


def predicted_history(cfg, L):
    """norm(e_k) for du = L e: e_{k+1} = (I - G_actual L) e_k (eq. 44), by matrix powers."""
    G_a, d, r, u0, _ = lifted_setup(cfg)
    M = np.eye(len(r)) - G_a @ L
    e = r - G_a @ u0 - d
    p = cfg.plant.noutputs
    history = []
    for _ in range(len(run_experiment(cfg).error_history)):
        history.append(error_norm(unlift(e, p), cfg.controller.norm))
        e = M @ e
    return history


@pytest.mark.parametrize("solver", ["direct", "clarabel"])
def test_qp_update_equals_the_closed_form_inverse(solver):
    cfg = make_config("ilc_qp", f"controller.solver={solver}")
    problem, plant = build(cfg)
    law = make_law(cfg)
    G = problem.nominal_lifted
    # The error ILC meets: trial 0's, smooth. Clarabel matches G^{-1} e to 5.5e-9 (measured).
    u0 = direct_collocation(problem, problem.collocation)[0]
    e0 = problem.reference - plant.run(u0)
    update = one_update(law, u0, e0)
    du = update.plan - u0
    exact = np.linalg.solve(G, lift(e0))
    assert np.abs(lift(du) - exact).max() < 1e-8 * np.abs(exact).max()
    assert update.diagnostics["constraint_residual"] < 1e-12
    # A rough random error: du grows to ~100 and cond(G) = 1.5e6; measured 8e-12.
    e = 0.1 * np.random.default_rng(0).normal(size=(100, 2))
    update = one_update(law, u0, e)
    du = update.plan - u0
    exact = np.linalg.solve(G, lift(e))
    assert np.abs(lift(du) - exact).max() < 1e-8 * np.abs(exact).max()
    np.testing.assert_allclose(
        update.diagnostics["constraint_residual"],
        np.abs(G @ lift(du) - lift(e)).max() / np.abs(e).max(),
        rtol=1e-6,
    )


def test_direct_and_cvxpy_ilc_qp_agree():
    # The same run through the factorisation and through the QP (Clarabel, refined).
    direct = run_experiment(make_config("ilc_qp"))
    qp = run_experiment(make_config("ilc_qp", "controller.solver=clarabel"))
    np.testing.assert_allclose(direct.error_history, qp.error_history, rtol=1e-9)
    scale = np.abs(qp.inputs).max()
    assert np.abs(direct.inputs - qp.inputs).max() < 1e-8 * scale
    assert direct.status == qp.status == "converged" and direct.iterations == 3


def test_qp_update_is_minimum_norm_when_the_model_has_more_inputs_than_outputs():
    # 2 outputs, 3 inputs: G du = e has many solutions; the QP picks pinv(G) e.
    cfg = make_config(
        "ilc_qp",
        "plant.B=[[0, 0, 0], [1, 0, 0.5], [0, 0, 0], [0, 1, 0.5]]",
        "nominal.B=[[0, 0, 0], [1, 0, 0.5], [0, 0, 0], [0, 1, 0.5]]",
        "controller.init=zeros",
    )
    problem, _ = build(cfg)
    e = np.random.default_rng(1).normal(size=(100, 2))
    for solver in ("direct", "clarabel"):
        law = make_law(
            cfg.model_copy(
                update={"controller": cfg.controller.model_copy(update={"solver": solver})}
            )
        )
        du = one_update(law, np.zeros((100, 3)), e).plan
        np.testing.assert_allclose(
            lift(du), np.linalg.pinv(problem.nominal_lifted) @ lift(e), atol=1e-7
        )


def test_ilc_qp_error_contracts_by_exactly_the_mismatch_factor_on_the_paper_plant():
    # G_actual = 0.8 G_nominal, so I - G_a G_n^{-1} = 0.2 I: e_k = 0.2^k e_0 in every norm.
    result = run_experiment(make_config("ilc_qp"))
    history = np.asarray(result.error_history)
    np.testing.assert_allclose(history[1:] / history[:-1], 0.2, rtol=1e-7)
    assert result.status == "converged" and result.iterations == 3
    assert result.plant_trials == 4


@pytest.mark.parametrize("gain", [0.5, 1.3, 1.9])
def test_ilc_qp_history_equals_the_iteration_operator(gain):
    cfg = make_config("ilc_qp", plant=velocity_gain_plant(gain))
    G_n = build(cfg)[0].nominal_lifted
    predicted = predicted_history(cfg, np.linalg.inv(G_n))
    np.testing.assert_allclose(run_experiment(cfg).error_history, predicted, rtol=1e-6)


def lqr_closed_form(G, q, r):
    """The ILC-LQR gain for Q = q I, R = r I in closed form.

    With A = I the Riccati equation reduces to P G (rI + G'PG)^{-1} G'P = q I. Writing
    Z = G'PG and G'G = V diag(lam) V', it becomes Z^2 (rI + Z)^{-1} = q G'G, solved
    eigenvalue by eigenvalue: z = (q lam + sqrt(q^2 lam^2 + 4 q lam r)) / 2. Then
    du = -K e = V diag(z / (r + z)) V' G^{-1} e.
    """
    lam, V = np.linalg.eigh(G.T @ G)
    z = (q * lam + np.sqrt((q * lam) ** 2 + 4 * q * lam * r)) / 2
    return -(V * (z / (r + z))) @ V.T @ np.linalg.inv(G)


def test_lqr_gain_equals_the_closed_form():
    cfg = make_config("ilc_lqr")
    problem, _ = build(cfg)
    law = make_law(cfg)
    K = lqr_closed_form(problem.nominal_lifted, 10.0, 0.1)
    np.testing.assert_allclose(law.K, K, rtol=1e-6, atol=1e-6 * np.abs(K).max())


def test_lqr_gain_with_full_weights_satisfies_riccati_and_finite_horizon_limit():
    # Per-sample weights (p x p, m x m), repeated along the trial, on a shorter trial.
    cfg = make_config(
        "ilc_lqr",
        "duration=3.0",
        "controller.Q=[[10, 1], [1, 5]]",
        "controller.R=[[0.2, 0], [0, 0.1]]",
    )
    problem, _ = build(cfg)
    G = problem.nominal_lifted
    Q = weight_matrix(cfg.controller.Q, 2, cfg.steps)
    R = weight_matrix(cfg.controller.R, 2, cfg.steps)
    K = lqr_gain(G, Q, R)
    # The finite-horizon Riccati recursion converges to the same gain (as dlqr's would).
    P = Q.copy()
    for _ in range(20000):
        P_next = Q + P - P @ G @ np.linalg.solve(R + G.T @ P @ G, G.T @ P)
        if np.abs(P_next - P).max() < 1e-12 * np.abs(P).max():
            break
        P = P_next
    K_recursion = np.linalg.solve(R + G.T @ P @ G, -G.T @ P)
    np.testing.assert_allclose(K, K_recursion, rtol=1e-6, atol=1e-6 * np.abs(K).max())


def test_ilc_lqr_history_equals_the_iteration_operator():
    cfg = make_config("ilc_lqr")
    K = make_law(cfg).K
    np.testing.assert_allclose(
        run_experiment(cfg).error_history, predicted_history(cfg, -K), rtol=1e-9
    )


def model_free_reference(cfg, u, step_difference="input"):
    """Eq. 37-43 written out with the TRUE adjoint G_actual^T, from the lifted matrices,
    starting from the lifted input ``u`` of trial 0."""
    G_a, d, r, _, _ = lifted_setup(cfg)
    params = cfg.controller
    history, previous = [], None
    for k in range(params.max_iterations + 1):
        e = r - G_a @ u - d
        size = error_norm(unlift(e, 2), params.norm)
        history.append(size)
        if size < params.tolerance or size > params.divergence_factor * history[0]:
            break
        if k == params.max_iterations:
            break
        h = G_a.T @ e
        alpha = params.initial_step
        if previous is not None:
            dh = h - previous[2]
            diff = u - previous[0] if step_difference == "input" else e - previous[1]
            if dh @ diff < 0:
                alpha = -(dh @ diff) / (dh @ dh)
        previous = (u, e, h)
        u = u + alpha * h
    return history


def test_model_free_ilc_equals_gradient_iteration_with_the_true_adjoint():
    # The BB iteration amplifies rounding ~10x per update (1e-14 at update 1, O(1) by
    # update 60, measured), so trial-by-trial equality is checked over the first 6.
    cfg = make_config("ilc_mf", "controller.max_iterations=6")
    result = run_experiment(cfg)
    expected = model_free_reference(cfg, lift(result.inputs[0]))
    np.testing.assert_allclose(result.error_history, expected, rtol=1e-9)


def test_every_model_free_update_is_the_bb_step_along_the_true_adjoint():
    # Over the whole run, from the stored trials: u_{k+1} - u_k = alpha_k G^T e_k (eq. 40)
    # with alpha_k from eq. 41-43.
    cfg = make_config("ilc_mf")
    result = run_experiment(cfg)
    G_a = discretize(cfg.plant, cfg.dt).lifted(cfg.steps)
    r = lift(result.reference)
    u = [lift(x) for x in result.inputs]
    h = [G_a.T @ (r - lift(y)) for y in result.outputs]
    for k in range(len(u) - 1):
        alpha = cfg.controller.initial_step
        if k > 0:
            dh, du = h[k] - h[k - 1], u[k] - u[k - 1]
            if dh @ du < 0:
                alpha = -(dh @ du) / (dh @ dh)
        assert result.step_sizes[k] == pytest.approx(alpha, rel=1e-7)
        step = alpha * h[k]
        assert np.abs(u[k + 1] - u[k] - step).max() < 1e-9 * np.abs(step).max()
    assert result.status == "converged"
    assert result.error_history[-1] < 0.01 <= min(result.error_history[:-1])
    # trial 0, then two plant trials per update: the trial and its time-reversed twin
    assert result.plant_trials == 1 + 2 * result.iterations


def test_model_free_ilc_with_the_printed_error_difference_diverges():
    # the literal eq. 42 against the 1e6 bound (growth_window=0: the reference has no such test)
    cfg = make_config("ilc_mf", "controller.step_difference=error", "controller.growth_window=0")
    result = run_experiment(cfg)
    expected = model_free_reference(cfg, lift(result.inputs[0]), "error")
    np.testing.assert_allclose(result.error_history, expected, rtol=1e-8)
    assert result.status == "diverged" and not result.converged
    assert result.error_history[-1] > 1e6 * result.error_history[0]


def measured_adjoint(law, plant, e):
    """h = G*(e) as the law measures it: its first update with alpha = initial_step = 1
    from u = 0 is u_1 = h (eq. 40)."""
    update = one_update(law, np.zeros_like(e), e, plant)
    assert update.diagnostics["step_size"] == 1.0
    return update.plan


def test_reversed_trial_adjoint_is_exact_for_symmetric_markov_parameters():
    cfg = make_config("ilc_mf", "controller.initial_step=1")
    problem, plant = build(cfg)
    G_a = discretize(cfg.plant, cfg.dt).lifted(cfg.steps)
    law = make_law(cfg)
    e = np.random.default_rng(3).normal(size=(100, 2))
    np.testing.assert_allclose(lift(measured_adjoint(law, plant, e)), G_a.T @ lift(e), atol=1e-12)
    assert plant.trials == 1
    # the request says what to run: the time-reversed error
    (request,) = law.requests(law.start()[1], one_trial(e), {})
    assert request.kind == "time_reversed_error"
    np.testing.assert_array_equal(request.u, e[::-1])


def one_trial(e):
    from ilctrack.core.protocol import Trial

    return Trial(u=np.zeros_like(e), y=np.zeros_like(e), e=e)


def test_per_channel_adjoint_is_exact_for_any_square_plant_and_nonzero_start():
    rng = np.random.default_rng(4)
    plant_model = random_plant(rng, 5, 2, 2)
    cfg = make_config(
        "ilc_mf",
        "controller.adjoint=per_channel",
        "controller.initial_step=1",
        "duration=4.0",
        "x0=[0.3, -0.2, 0.1, 0.5, 0.0]",
        plant=plant_model,
        nominal=plant_model,
    )
    problem, plant = build(cfg)
    G_a = discretize(cfg.plant, cfg.dt).lifted(cfg.steps)
    law = make_law(cfg)
    e = rng.normal(size=(cfg.steps, 2))
    h = measured_adjoint(law, plant, e)
    np.testing.assert_allclose(lift(h), G_a.T @ lift(e), rtol=1e-9, atol=1e-12)
    assert plant.trials == 1 + 4  # the free response once, then one trial per channel pair
    # whereas one reversed trial gives tau G tau e, which is not G^T e for this plant
    reversed_cfg = make_config(
        "ilc_mf",
        "controller.initial_step=1",
        "duration=4.0",
        "x0=[0.3, -0.2, 0.1, 0.5, 0.0]",
        plant=plant_model,
        nominal=plant_model,
    )
    h_reversed = measured_adjoint(make_law(reversed_cfg), plant, e)
    assert np.abs(lift(h_reversed) - G_a.T @ lift(e)).max() > 1e-3


def test_model_free_ilc_with_a_nonzero_initial_state_subtracts_the_free_response():
    cfg = make_config("ilc_mf", "x0=[0.05, 0, -0.05, 0]", "controller.max_iterations=6")
    result = run_experiment(cfg)
    expected = model_free_reference(cfg, lift(result.inputs[0]))
    np.testing.assert_allclose(result.error_history, expected, rtol=1e-9)
    assert result.plant_trials == 1 + 2 * (len(result.error_history) - 1) + 1


def test_trials_record_inputs_and_outputs_of_every_trial():
    cfg = make_config("ilc_lqr")
    result = run_experiment(cfg)
    G_a, d, r, _, _ = lifted_setup(cfg)
    assert result.inputs.shape == (4, 100, 2) and result.outputs.shape == (4, 100, 2)
    for u, y in zip(result.inputs, result.outputs, strict=True):
        np.testing.assert_allclose(lift(y), G_a @ lift(u) + d, atol=1e-12)


def test_lqr_gain_equals_hewers_policy_iteration():
    # the iteration-domain LQR (A = I, B = -G, paper eq. 32-36) by Hewer's (Newton-
    # Kleinman) iteration: from a stabilising K, P solves the Lyapunov equation of A - B K
    # and K = (R + B^T P B)^-1 B^T P A; apart from scipy's DARE and the law's SVD form
    from ilctrack.controllers.ilc_lqr import gain

    cfg = make_config("ilc_lqr", "duration=2.0", "controller.Q=10.0", "controller.R=0.1")
    problem = build(cfg)[0]
    G = problem.nominal.lifted(problem.N)
    I = np.eye(G.shape[0])
    A, B, Q, R = I, -G, 10 * I, 0.1 * np.eye(G.shape[1])
    K = -0.5 * np.linalg.inv(G)  # A - B K = I / 2: stable
    for _ in range(50):
        closed = A - B @ K
        P = scipy.linalg.solve_discrete_lyapunov(closed.T, Q + K.T @ R @ K)
        K_next = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        if np.abs(K_next - K).max() < 1e-13 * np.abs(K).max():
            break
        K = K_next
    np.testing.assert_allclose(gain(cfg.controller, problem), K_next, rtol=1e-7, atol=1e-9)
