"""The condensed MPC backend (ilctrack.core.qp) against the cvxpy backend, the reference: the
same trajectory to 1e-6 with the limits inactive, binding at times, and binding always;
on the paper's plant and on random plants and weights not in the repository."""

import numpy as np
import pytest

from ilctrack.core.qp import CondensedQP, prediction_matrices
from ilctrack.experiment.runner import RunStatus, run_experiment
from tests.conftest import build, make_config, make_law, random_plant


def trajectories(cfg_cvxpy, cfg_condensed):
    out = []
    for cfg in (cfg_cvxpy, cfg_condensed):
        _, plant = build(cfg)
        policy = make_law(cfg).start()[0]
        out.append((policy, *plant.run_closed_loop(policy, cfg.steps)))
    return out


@pytest.mark.parametrize("limits", ["[-5.0, 5.0]", "[-1.0, 1.0]", "[-0.3, 0.3]", "null"])
def test_condensed_equals_cvxpy_on_the_paper_plant(limits):
    cvx = make_config("mpc", f"input_limits={limits}", "controller.backend=cvxpy")
    fast = make_config("mpc", f"input_limits={limits}", "controller.backend=condensed")
    (_, u_ref, y_ref), (policy, u, y) = trajectories(cvx, fast)
    assert np.abs(u - u_ref).max() <= 1e-6
    assert np.abs(y - y_ref).max() <= 1e-6
    if limits in ("[-1.0, 1.0]", "[-0.3, 0.3]"):
        assert policy.qp.active_set_solves > 0  # the bounds did bind: DAQP was exercised
        low, high = fast.input_limits
        assert u.min() >= low - 1e-9 and u.max() <= high + 1e-9


@pytest.mark.parametrize("seed", [1, 2])
def test_condensed_equals_cvxpy_on_random_plants(seed):
    rng = np.random.default_rng(seed)
    plant = random_plant(rng, 3, 2, 2)
    nominal = random_plant(rng, 3, 2, 2)
    Q = rng.uniform(0.5, 5.0)
    R = rng.uniform(0.01, 0.5)
    common = (
        "duration=3.0",
        "controller.horizon=7",
        "controller.iterations=1",
        f"controller.Q={Q}",
        f"controller.R={R}",
        "input_limits=[-0.5, 0.5]",
    )
    cvx = make_config(
        "mpc",
        *common,
        "controller.backend=cvxpy",
        plant=plant,
        nominal=nominal,
        collocation=None,
        x0=[0.3, -0.2, 0.1],
    )
    fast = make_config(
        "mpc",
        *common,
        "controller.backend=condensed",
        plant=plant,
        nominal=nominal,
        collocation=None,
        x0=[0.3, -0.2, 0.1],
    )
    (_, u_ref, y_ref), (_, u, y) = trajectories(cvx, fast)
    assert np.abs(u - u_ref).max() <= 1e-6
    assert np.abs(y - y_ref).max() <= 1e-6


def test_condensed_cost_is_the_mpc_cost():
    """U^T W U - 2 g^T U + |r - Psi x|_Q^2 equals the cost of eq. 21-22 by simulation."""
    cfg = make_config("mpc")
    problem, _ = build(cfg)
    model, H = problem.nominal, 6
    Q, R = np.diag([3.0, 1.0]), np.diag([0.2, 0.5])
    qp = CondensedQP(model, H, Q, R, None)
    Psi, _ = prediction_matrices(model, H)
    rng = np.random.default_rng(0)
    x, r, U = rng.normal(size=4), rng.normal(size=2 * H), rng.normal(size=2 * H)
    _, y = model.simulate(U.reshape(H, 2), x)
    e = r.reshape(H, 2) - y
    direct = np.einsum("ki,ij,kj->", e, Q, e) + np.einsum(
        "ki,ij,kj->", U.reshape(H, 2), R, U.reshape(H, 2)
    )
    g = qp._F @ (r - Psi @ x)
    free = r - Psi @ x
    condensed = U @ qp.hessian @ U - 2 * g @ U + free @ np.kron(np.eye(H), Q) @ free
    assert condensed == pytest.approx(direct, rel=1e-12)


def test_condensed_run_matches_cvxpy_run_metrics():
    cvx = run_experiment(make_config("mpc", "controller.iterations=1", "controller.backend=cvxpy"))
    fast = run_experiment(
        make_config("mpc", "controller.iterations=1", "controller.backend=condensed")
    )
    assert fast.status == cvx.status
    assert fast.error_history == pytest.approx(cvx.error_history, abs=1e-6)
    assert fast.status in (RunStatus.COMPLETED, RunStatus.CONVERGED)


def test_non_finite_state_gives_non_finite_input():
    policy = make_law(make_config("mpc", "controller.backend=condensed")).start()[0]
    with np.errstate(invalid="ignore"):  # as the plant runs a trial
        assert np.isnan(policy(0, np.array([np.nan, 0, 0, 0]))).all()
        assert not np.isfinite(policy(0, np.array([np.inf, 0, 0, 0]))).all()
