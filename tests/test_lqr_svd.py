"""ILC-LQR's closed-form gain (one SVD) against scipy's Riccati solver, the reference."""

import numpy as np
import pytest
import scipy.linalg

from ilctrack.controllers.ilc_lqr import lqr_gain, lqr_gain_svd
from ilctrack.experiment.runner import run_experiment
from tests.conftest import build, make_config


def relative(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.mark.parametrize(("q", "r"), [(10.0, 0.1), (1.0, 1.0), (2.0, 0.01)])
def test_svd_gain_equals_dare_gain_on_the_paper_model(q, r):
    problem, _ = build(make_config("ilc_lqr", "duration=4.0"))
    G = problem.G.matrix
    n = G.shape[0]
    reference = lqr_gain(G, q * np.eye(n), r * np.eye(n))
    assert relative(lqr_gain_svd(G, q, r), reference) <= 1e-8


def riccati_residual(P, G, q, r):
    """|P G (R + G^T P G)^{-1} G^T P - Q| / |P|: zero for a solution of eq. 35 (A = I)."""
    n = G.shape[0]
    X = np.linalg.solve(r * np.eye(n) + G.T @ P @ G, G.T @ P)
    return float(np.abs(P @ G @ X - q * np.eye(n)).max() / np.abs(P).max())


def test_where_they_differ_the_closed_form_solves_the_riccati_equation_better():
    """q / r small makes scipy's Riccati solve lose digits (cond(G) ~ 1e5): the gains differ
    by 3e-8; the closed form's P = q U diag(p) U^T has the smaller residual."""
    problem, _ = build(make_config("ilc_lqr", "duration=4.0"))
    G, q, r = problem.G.matrix, 0.3, 7.0
    n = G.shape[0]
    U, s, _ = np.linalg.svd(G * np.sqrt(q / r))
    P_svd = q * (U * (0.5 + np.sqrt(0.25 + 1 / s**2))) @ U.T
    P_dare = scipy.linalg.solve_discrete_are(np.eye(n), -G, q * np.eye(n), r * np.eye(n))
    assert riccati_residual(P_svd, G, q, r) <= 1e-14
    assert riccati_residual(P_svd, G, q, r) < riccati_residual(P_dare, G, q, r)
    assert relative(lqr_gain_svd(G, q, r), lqr_gain(G, q * np.eye(n), r * np.eye(n))) <= 1e-6


def test_svd_gain_equals_dare_gain_with_full_weights():
    rng = np.random.default_rng(3)
    n = 30
    G = np.tril(rng.normal(size=(n, n))) + 3 * np.eye(n)
    A, B = rng.normal(size=(n, n)), rng.normal(size=(n, n))
    Q, R = A @ A.T + 0.5 * np.eye(n), B @ B.T + 0.1 * np.eye(n)
    assert relative(lqr_gain_svd(G, Q, R), lqr_gain(G, Q, R)) <= 1e-8


def test_semidefinite_input_weight_falls_back_to_the_riccati_solver():
    rng = np.random.default_rng(4)
    n = 12
    G = np.tril(rng.normal(size=(n, n))) + 3 * np.eye(n)
    R = np.diag([0.0] + [1.0] * (n - 1))
    assert relative(lqr_gain_svd(G, 2.0, R), lqr_gain(G, 2.0 * np.eye(n), R)) <= 1e-12


def test_ilc_lqr_runs_past_the_old_riccati_limit():
    """N = 500 (a 1000 x 1000 G; the Riccati solver stopped at 800 rows): the gain from one
    SVD, about a second."""
    result = run_experiment(
        make_config("ilc_lqr", "dt=0.02", "controller.max_iterations=3", "controller.init=zeros")
    )
    assert result.status.value in ("converged", "max_iterations")
    assert len(result.error_history) >= 2


def test_a_gain_the_riccati_solver_could_not_find():
    """R = 1e23: scipy's solve_discrete_are fails; the closed form gives K = sqrt(q / r)
    V diag(k) U^T with k = 2 / (s' + sqrt(s'^2 + 4)) -> 1 as s' = s sqrt(q / r) -> 0."""
    problem, _ = build(make_config("ilc_lqr"))
    G = problem.G.matrix
    K = lqr_gain_svd(G, 10.0, 1e23)
    U, s, Vt = np.linalg.svd(G)
    expected = -np.sqrt(10.0 / 1e23) * (Vt.T @ U.T)  # k = 1 to within s' ~ 1e-11
    assert relative(K, expected) <= 1e-9
