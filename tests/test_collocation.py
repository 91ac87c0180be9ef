"""Direct collocation (paper eq. 25) against the closed-form minimum-norm solution."""

from dataclasses import replace

import numpy as np
import pytest

from ilctrack.core.collocation import CollocationPlan, direct_collocation, waypoint_steps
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


# ---- the direct path (KKT solve, DAQP when a bound is active) against cvxpy ----------------


def cvxpy_and_direct(problem, plan, backend="clarabel"):
    """Eq. 25 solved by the cvxpy reference and by the direct path (nothing kept between)."""
    import ilctrack.core.collocation as collocation

    reference = collocation._solve_cvxpy(problem, replace(plan, solver=backend))
    direct = collocation._solve_direct(problem, replace(plan, solver="direct"))
    return reference, direct


def random_problem(seed: int, limit_scale: float | None):
    """A random plant, waypoints, start and goal (none of them the repo's), its input limits
    ``limit_scale`` times the largest input of the unbounded plan (None: no limits)."""
    import ilctrack.core.collocation as collocation
    from ilctrack.core.models import DiscreteStateSpace
    from ilctrack.core.problem import TrackingProblem

    rng = np.random.default_rng(seed)
    n, m, p = int(rng.integers(2, 6)), int(rng.integers(1, 4)), int(rng.integers(1, 3))
    N = int(rng.integers(20, 70))
    A = rng.normal(size=(n, n))
    A *= rng.uniform(0.7, 1.05) / max(abs(np.linalg.eigvals(A)))  # stable or mildly not
    model = DiscreteStateSpace(
        A=A, B=rng.normal(size=(n, m)), C=rng.normal(size=(p, n)), dt=float(rng.uniform(0.01, 1))
    )
    count = int(rng.integers(1, 4))
    steps = tuple(sorted(int(s) for s in rng.choice(np.arange(2, N - 1), count, replace=False)))
    plan = CollocationPlan(
        steps=steps,
        positions=tuple(tuple(rng.normal(size=p)) for _ in steps),
        terminal_state=rng.normal(size=n) * 0.5,
        solver="direct",
    )
    x0 = rng.normal(size=n) * 0.5
    problem = TrackingProblem(
        nominal=model, reference=np.zeros((N, p)), x0=x0, input_limits=None, collocation=plan
    )
    if limit_scale is None:
        return problem, plan
    peak = np.abs(collocation._solve_direct(problem, plan)[0]).max()
    limits = (-limit_scale * peak, limit_scale * peak)
    return replace(problem, input_limits=limits), plan


def assert_same_plan(reference, direct, atol=1e-8):
    scale = max(1.0, np.abs(reference[0]).max())
    np.testing.assert_allclose(direct[0], reference[0], rtol=0, atol=atol * scale)
    np.testing.assert_allclose(
        direct[1], reference[1], rtol=0, atol=atol * max(1.0, np.abs(reference[1]).max())
    )


@pytest.mark.parametrize("limits", [None, [-5.0, 5.0], [-0.5, 0.5]])
def test_direct_collocation_equals_cvxpy_on_the_paper_plan(limits):
    cfg = make_config("dc", f"input_limits={limits}" if limits else "input_limits=null")
    problem, _ = build(cfg)
    reference, direct = cvxpy_and_direct(problem, problem.collocation)
    assert_same_plan(reference, direct)
    if limits == [-0.5, 0.5]:
        assert np.isclose(np.abs(direct[0]).max(), 0.5)  # a bound is active


def test_the_paper_defaults_to_the_direct_path():
    cfg = make_config("ilc_qp")
    assert cfg.collocation.solver == "direct"
    assert build(cfg)[0].collocation.solver == "direct"


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(8))
def test_direct_collocation_equals_cvxpy_on_random_plants(seed):
    import ilctrack.core.collocation as collocation

    free, plan = random_problem(seed, None)
    assert_same_plan(*cvxpy_and_direct(free, plan))
    # limits 1.5x the plan's peak: inactive, the KKT solve alone answers (DAQP never runs)
    loose, _ = random_problem(seed, 1.5)
    daqp_calls = []
    solve_daqp = collocation._solve_daqp
    collocation._solve_daqp = lambda *a: daqp_calls.append(1) or solve_daqp(*a)
    try:
        reference, direct = cvxpy_and_direct(loose, plan)
    finally:
        collocation._solve_daqp = solve_daqp
    assert daqp_calls == []
    assert_same_plan(reference, direct)
    # limits 0.8x the peak: active, through DAQP
    tight, _ = random_problem(seed, 0.8)
    try:
        reference = collocation._solve_cvxpy(tight, replace(plan, solver="clarabel"))
    except SolverFailure as failure:  # too tight for these waypoints: the same verdict
        with pytest.raises(SolverFailure) as direct_failure:
            collocation._solve_direct(tight, plan)
        assert direct_failure.value.status is failure.status
    else:
        direct = collocation._solve_direct(tight, plan)
        assert_same_plan(reference, direct)
        low, high = tight.input_limits
        assert low - 1e-10 <= direct[0].min() and direct[0].max() <= high + 1e-10
        assert np.isclose(np.abs(direct[0]).max(), high)  # the peak was outside: active


@pytest.mark.parametrize("seed", range(4))
def test_limits_far_too_tight_are_infeasible_on_both_paths(seed):
    problem, plan = random_problem(seed, 0.01)
    reference_status = direct_status = None
    import ilctrack.core.collocation as collocation

    with pytest.raises(SolverFailure) as failure:
        collocation._solve_cvxpy(problem, replace(plan, solver="clarabel"))
    reference_status = failure.value.status
    with pytest.raises(SolverFailure) as failure:
        collocation._solve_direct(problem, plan)
    direct_status = failure.value.status
    assert reference_status is direct_status is SolveStatus.INFEASIBLE
    assert str(failure.value) == "direct collocation: the solver reported infeasible"


def test_contradictory_waypoints_are_infeasible_on_both_paths():
    """Two waypoints at one step (the config refuses that; the core meets it here) with
    different positions: E has dependent rows and b is outside its range."""
    import ilctrack.core.collocation as collocation

    problem, plan = random_problem(3, None)
    step, position = plan.steps[0], np.asarray(plan.positions[0])
    clash = replace(plan, steps=(step, step), positions=(tuple(position), tuple(position + 1)))
    for solve_with in (
        lambda: collocation._solve_cvxpy(problem, replace(clash, solver="clarabel")),
        lambda: collocation._solve_direct(problem, clash),
    ):
        with pytest.raises(SolverFailure) as failure:
            solve_with()
        assert failure.value.status is SolveStatus.INFEASIBLE
    # the same waypoint twice: dependent rows, consistent, the plan of the waypoint once
    twice = replace(
        plan, steps=(step, step) + plan.steps[1:], positions=(plan.positions[0],) + plan.positions
    )
    once = collocation._solve_direct(problem, plan)
    np.testing.assert_allclose(collocation._solve_direct(problem, twice)[0], once[0], atol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_waypoint_constraints_are_the_simulated_states(seed):
    """E u + (the free response) is C x_s at every waypoint and x_N, x from simulation."""
    from ilctrack.core.collocation import waypoint_constraints

    problem, plan = random_problem(seed, None)
    model, N = problem.nominal, problem.N
    E, b = waypoint_constraints(problem, plan)
    u = np.random.default_rng(seed + 100).normal(size=(N, model.ninputs))
    x, _ = model.simulate(u, problem.x0)
    reached = np.concatenate([model.C @ x[s] for s in plan.steps] + [x[N]])
    goal = np.concatenate([np.asarray(p) for p in plan.positions] + [plan.terminal_state])
    np.testing.assert_allclose(
        E @ u.reshape(-1) - b, reached - goal, atol=1e-9 * max(1, abs(reached).max())
    )


def test_where_daqp_cannot_decide_or_the_problem_is_large_the_reference_solves_it(monkeypatch):
    import ilctrack.core.collocation as collocation

    problem, plan = random_problem(4, 0.8)  # bounds active, feasible (DAQP solves it)
    reference = collocation._solve_cvxpy(problem, replace(plan, solver="clarabel"))
    backends = []
    solve_cvxpy = collocation._solve_cvxpy
    monkeypatch.setattr(
        collocation, "_solve_cvxpy", lambda p, q: backends.append(q.solver) or solve_cvxpy(p, q)
    )
    assert_same_plan(reference, collocation._solve_direct(problem, plan))
    assert backends == []
    monkeypatch.setattr(collocation, "_solve_daqp", lambda *a: None)  # DAQP undecided
    assert_same_plan(reference, collocation._solve_direct(problem, plan))
    assert backends == [collocation.REFERENCE_BACKEND]
    monkeypatch.undo()
    monkeypatch.setattr(collocation, "DAQP_MAX_INPUTS", problem.N * problem.nominal.ninputs - 1)
    monkeypatch.setattr(
        collocation, "_solve_cvxpy", lambda p, q: backends.append(q.solver) or solve_cvxpy(p, q)
    )
    assert_same_plan(reference, collocation._solve_direct(problem, plan))
    assert backends == [collocation.REFERENCE_BACKEND] * 2
