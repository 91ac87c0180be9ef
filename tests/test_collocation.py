"""Direct collocation (paper eq. 25) against the closed-form minimum-norm solution."""

import numpy as np
import pytest

from ilctrack.core.collocation import direct_collocation, waypoint_steps
from ilctrack.core.solve import SolverFailure, SolveStatus
from ilctrack.experiment.runner import run_experiment
from tests.conftest import build, make_config


def state_map(A, B, N, k):
    """S with x_k = A^k x0 + S U (U lifted, time-major)."""
    n, m = B.shape
    S = np.zeros((n, N * m))
    for j in range(k):
        S[:, j * m : (j + 1) * m] = np.linalg.matrix_power(A, k - 1 - j) @ B
    return S


def minimum_norm_collocation(cfg):
    """min ||U||^2 s.t. the waypoint and terminal equalities, by the pseudo-inverse."""
    problem, _ = build(cfg)
    A, B, C = problem.nominal.A, problem.nominal.B, problem.nominal.C
    N, x0 = problem.N, problem.x0
    goal = cfg.collocation.terminal_state or np.zeros(len(x0))
    rows, rhs = [], []
    steps = waypoint_steps([wp.fraction for wp in cfg.collocation.waypoints], N)
    for step, wp in zip(steps, cfg.collocation.waypoints, strict=True):
        rows.append(C @ state_map(A, B, N, step))
        rhs.append(np.asarray(wp.position) - C @ np.linalg.matrix_power(A, step) @ x0)
    rows.append(state_map(A, B, N, N))
    rhs.append(np.asarray(goal) - np.linalg.matrix_power(A, N) @ x0)
    U = np.linalg.pinv(np.vstack(rows)) @ np.concatenate(rhs)
    return U.reshape(N, -1)


def test_collocation_equals_the_minimum_norm_solution():
    cfg = make_config("dc")
    problem, _ = build(cfg)
    u, x = direct_collocation(problem, problem.collocation)
    np.testing.assert_allclose(u, minimum_norm_collocation(cfg), atol=1e-7)
    assert np.abs(u).max() < 5  # the paper's limits are inactive


def test_collocation_meets_the_waypoints_on_the_nominal_model():
    cfg = make_config("dc")
    problem, _ = build(cfg)
    u, x = direct_collocation(problem, problem.collocation)
    _, y = problem.nominal.simulate(u, problem.x0)
    assert waypoint_steps([wp.fraction for wp in cfg.collocation.waypoints], 100) == [25, 50, 75]
    # y[k] is the output at step k + 1 (ilctrack.core.signals)
    np.testing.assert_allclose(y[[24, 49, 74]], [[-1, 1], [-2, 0], [-1, -1]], atol=1e-8)
    np.testing.assert_allclose(x[-1], 0, atol=1e-8)
    np.testing.assert_allclose(x[1:] @ problem.nominal.C.T, y, atol=1e-8)


def test_collocation_from_another_start_and_to_another_goal():
    cfg = make_config("dc", "x0=[0.2, 0.1, -0.1, 0.0]", "collocation.terminal_state=[0.1, 0, 0, 0]")
    problem, _ = build(cfg)
    u, x = direct_collocation(problem, problem.collocation)
    np.testing.assert_allclose(u, minimum_norm_collocation(cfg), atol=1e-7)
    np.testing.assert_allclose(x[-1], [0.1, 0, 0, 0], atol=1e-8)


def test_active_limits_are_respected_and_cost_more_energy():
    free = make_config("dc")
    tight = make_config("dc", "input_limits=[-0.5, 0.5]")
    u_free, _ = direct_collocation(build(free)[0], build(free)[0].collocation)
    u_tight, x = direct_collocation(build(tight)[0], build(tight)[0].collocation)
    assert np.abs(u_free).max() > 0.5  # so the limit is active
    assert np.abs(u_tight).max() <= 0.5 + 1e-8
    assert np.sum(u_tight**2) > np.sum(u_free**2)
    np.testing.assert_allclose(x[-1], 0, atol=1e-7)


def test_limits_too_tight_to_reach_the_waypoints_are_infeasible():
    cfg = make_config("dc", "input_limits=[-0.1, 0.1]")
    with pytest.raises(SolverFailure) as failure:
        direct_collocation(build(cfg)[0], build(cfg)[0].collocation)
    assert failure.value.status is SolveStatus.INFEASIBLE
    result = run_experiment(cfg)
    assert result.status == "solver_failed"
    assert "infeasible" in result.message
    assert result.plant_trials == 0 and result.error_history == []


def test_a_problem_solved_again_is_the_first_answer_bit_for_bit(monkeypatch):
    import ilctrack.core.collocation as collocation

    cfg = make_config("dc", "collocation.waypoints.1.position=[-1.7, 0.3]")  # not the paper's
    problem, _ = build(cfg)
    calls = []
    solve_once = collocation._solve_collocation
    monkeypatch.setattr(
        collocation, "_solve_collocation", lambda *a: calls.append(1) or solve_once(*a)
    )
    monkeypatch.setattr(collocation, "_SOLVED", {})
    u1, x1 = direct_collocation(problem, problem.collocation)
    u1[0, 0] += 1.0  # the caller's copy: the kept answer stays
    u2, x2 = direct_collocation(problem, problem.collocation)
    assert len(calls) == 1
    fresh_u, fresh_x = solve_once(problem, problem.collocation)
    assert np.array_equal(u2, fresh_u) and np.array_equal(x2, fresh_x)
    assert np.array_equal(x1, x2) and u1[0, 0] == u2[0, 0] + 1.0
    # any number of the problem changed: solved anew
    other = make_config("dc", "collocation.waypoints.1.position=[-1.7, 0.30000000001]")
    problem_other, _ = build(other)
    u3, _ = direct_collocation(problem_other, problem_other.collocation)
    assert len(calls) == 2 and not np.array_equal(u3, u2)
