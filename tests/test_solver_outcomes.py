"""Solver outcomes are data: a failed or inaccurate solve is a status, never a number."""

import cvxpy as cp
import numpy as np
import pytest

from ilctrack.core import solve as solve_module
from ilctrack.core.solve import SolverFailure, SolveStatus, solve
from ilctrack.experiment.runner import run_experiment
from tests.conftest import make_config


class FakeProblem:
    """Stands in for a cvxpy problem that ends with a given status."""

    def __init__(self, status):
        self.status = status

    def solve(self, **options):
        if self.status == "raise":
            raise cp.error.SolverError("Solver 'CLARABEL' failed.\nTry another solver")


@pytest.mark.parametrize(
    "status,expected",
    [
        (cp.OPTIMAL_INACCURATE, SolveStatus.INACCURATE),
        (cp.INFEASIBLE, SolveStatus.INFEASIBLE),
        (cp.INFEASIBLE_INACCURATE, SolveStatus.INFEASIBLE),
        (cp.UNBOUNDED, SolveStatus.UNBOUNDED),
        (cp.USER_LIMIT, SolveStatus.INACCURATE),
        (cp.SOLVER_ERROR, SolveStatus.ERROR),
        ("raise", SolveStatus.ERROR),
    ],
)
def test_every_non_optimal_status_raises_with_its_status(status, expected):
    with pytest.raises(SolverFailure) as failure:
        solve(FakeProblem(status), "clarabel", "test problem")
    assert failure.value.status is expected
    assert str(failure.value).startswith(f"test problem: the solver reported {expected.value}")
    assert "\n" not in str(failure.value)


def test_an_optimal_solve_passes_and_leaves_the_solution_in_the_problem():
    # min |x - c|^2 s.t. sum(x) = 1: x = c + (1 - sum c) / n, a closed form
    c = np.array([0.3, -1.2, 2.0])
    x = cp.Variable(3)
    problem = cp.Problem(cp.Minimize(cp.sum_squares(x - c)), [cp.sum(x) == 1])
    for backend in ("clarabel", "osqp"):
        solve(problem, backend, "test problem", precise=True)
        np.testing.assert_allclose(x.value, c + (1 - c.sum()) / 3, atol=1e-6)


def test_a_failed_qp_update_stops_the_run_and_keeps_the_trials_before_it(monkeypatch):
    cfg = make_config("ilc_qp", "controller.solver=clarabel")
    calls = {"n": 0}
    real = solve_module.solve

    def failing_second_update(problem, solver, what, precise=False):
        if what.startswith("ILC-QP update"):
            calls["n"] += 1
            if calls["n"] == 2:
                raise SolverFailure(what, SolveStatus.INACCURATE)
        return real(problem, solver, what, precise)

    monkeypatch.setattr("ilctrack.controllers.ilc_qp.solve", failing_second_update)
    result = run_experiment(cfg)
    assert result.status == "solver_failed" and result.solver_status == "inaccurate"
    assert result.message == "ILC-QP update 2: the solver reported inaccurate"
    # trial 0 and the trial after update 1 ran; the failed update's input never did
    assert len(result.error_history) == 2 and result.plant_trials == 2
    np.testing.assert_allclose(result.error_history[1] / result.error_history[0], 0.2, rtol=1e-6)


def test_mpc_on_a_plant_that_blows_up_is_a_status_not_a_crash():
    # An unstable scalar plant the limited input cannot hold: x grows 22026x per step,
    # until the MPC problem's data are too large to solve.
    unstable = {"A": [[100.0]], "B": [[1.0]], "C": [[1.0]]}
    common = dict(
        plant=unstable,
        nominal=unstable,
        x0=[1.0],
        reference={"kind": "samples", "values": [[0.0]] * 100},
    )
    cfg = make_config("mpc", "controller.iterations=2", "controller.backend=cvxpy", **common)
    result = run_experiment(cfg)
    assert result.status == "solver_failed" and result.message.startswith("MPC step ")
    # the unfinished trial is not recorded as if it were one
    assert result.error_history == [] and result.plant_trials == 1
    # the condensed QP of this model (A^20 ~ 1e87) cannot even be factored: before trial 0
    condensed = run_experiment(make_config("mpc", "controller.iterations=2", **common))
    assert condensed.status == "solver_failed"
    assert condensed.message.startswith("MPC condensed QP: ") and condensed.plant_trials == 0


def test_mpc_given_a_non_finite_state_returns_a_non_finite_input():
    from tests.conftest import make_law

    mpc = make_law(make_config("mpc")).start()[0]
    assert np.isnan(mpc(0, np.array([np.inf, 0, 0, 0]))).all()


def test_status_strings_are_cvxpys():
    from ilctrack.core.solve import _STATUS

    assert {
        cp.OPTIMAL,
        cp.OPTIMAL_INACCURATE,
        cp.INFEASIBLE,
        cp.INFEASIBLE_INACCURATE,
        cp.UNBOUNDED,
        cp.UNBOUNDED_INACCURATE,
        cp.USER_LIMIT,
    } == set(_STATUS)


def test_osqp_on_the_papers_ill_conditioned_qp_is_reported_not_used():
    # OSQP (first order) cannot solve the ILC-QP with cond(G_nominal) = 1.5e6 and reports
    # it infeasible, although G_nominal is invertible: the run says so and stops.
    result = run_experiment(make_config("ilc_qp", "controller.solver=osqp"))
    assert result.status == "solver_failed" and result.solver_status == "infeasible"
    assert result.error_history == [pytest.approx(0.4)] and result.plant_trials == 1
    scs = run_experiment(make_config("ilc_qp", "controller.solver=scs"))
    assert scs.status == "converged" and scs.iterations == 3


def test_lqr_gain_that_cannot_be_computed_is_a_status():
    # (R = 1e23 used to fail scipy's Riccati solver; the closed form from the SVD finds that
    # gain, sqrt(Q / R) about 1e-11: tests/test_lqr_svd.py.) sqrt(Q / R) overflows here.
    result = run_experiment(make_config("ilc_lqr", "controller.Q=1e300", "controller.R=1e-300"))
    assert result.status == "solver_failed" and result.solver_status == "solver_error"
    assert result.message.startswith("ILC-LQR gain: ")
    assert result.plant_trials == 0  # the gain is computed before the first trial


def test_mpc_data_cvxpy_refuses_is_a_status():
    result = run_experiment(
        make_config(
            "mpc", "controller.Q=1e160", "controller.iterations=1", "controller.backend=cvxpy"
        )
    )
    assert result.status == "solver_failed" and result.message.startswith("MPC step 0: ")


def test_a_run_with_huge_limits_still_writes_its_plots(tmp_path):
    from ilctrack.results.run_folder import write_run

    result = run_experiment(make_config("dc", "input_limits=[-1e308, 1e308]"))
    folder = write_run(result, tmp_path)
    assert (folder / "inputs.png").stat().st_size > 0
