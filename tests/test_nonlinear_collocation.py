"""Direct collocation (paper eq. 25) on a nonlinear nominal model: the CasADi + IPOPT NLP of
:mod:`ilctrack.core.collocation_nlp`, checked three independent ways.

* On a linear ODE the NLP is the linear path's QP (cvxpy) on the same discrete map (the RK4
  step's own matrices, exact for a linear ODE), to 1e-6, with and without active limits.
* On a pendulum not in the repository (other mass, length, damping, a 1.2 rad swing, a
  second waypoint and a terminal state off rest) the planned states satisfy the nonlinear
  dynamics integrated apart from ilctrack (numpy right-hand side, scipy ``solve_ivp`` at
  rtol 1e-10 with the planned inputs held over each sample) and meet the waypoints and the
  terminal state, to 1e-6.
* Limits too tight to reach a waypoint end ``infeasible``, as the linear path does, and a
  run says so in its status with no plant trial.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ilctrack.config.load import validate
from ilctrack.core.collocation import CollocationPlan, direct_collocation, waypoint_steps
from ilctrack.core.models import DiscreteStateSpace
from ilctrack.core.nonlinear import OdeModel
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.solve import SolverFailure, SolveStatus
from ilctrack.experiment.runner import run_experiment


def spring_mass(k: float = 3.0, c: float = 0.4, mass: float = 0.7) -> OdeModel:
    """A linear mass-spring-damper with a second, integrating output (not in the repo)."""
    return OdeModel.from_expressions(
        states=["p", "v", "s"],
        inputs=["f", "g"],
        parameters={"k": k, "c": c, "mass": mass},
        dynamics={"p": "v", "v": "(f - k*p - c*v)/mass", "s": "p + 0.5*g"},
        outputs={"position": "p", "area": "s"},
    )


def plan_for(N: int, fractions, positions, terminal) -> CollocationPlan:
    return CollocationPlan(
        steps=tuple(waypoint_steps(fractions, N)),
        positions=tuple(tuple(p) for p in positions),
        terminal_state=np.asarray(terminal, dtype=float),
        solver="clarabel",
    )


@pytest.mark.parametrize("limits", [None, (-2.5, 2.5)])
def test_on_a_linear_ode_the_nlp_is_the_linear_collocation(limits):
    ode = spring_mass()
    assert ode.is_linear
    nominal = ode.discretize(0.05, substeps=6)
    N = 60
    x0 = np.array([0.1, 0.0, 0.0])
    plan = plan_for(N, [0.3, 0.6], [[0.8, 0.2], [-0.4, 0.5]], [0.0, 0.0, 0.3])
    nonlinear = TrackingProblem(
        nominal=nominal, reference=np.zeros((N, 2)), x0=x0, input_limits=limits, collocation=plan
    )
    u, x = direct_collocation(nonlinear, plan)
    # the same discrete map as a matrix model: the RK4 step of a linear ODE is linear, and
    # its Jacobians (constant along any trajectory) are its matrices
    ltv = nominal.linearise(np.zeros((N, 2)), x0)
    A, B, C = ltv.A[0], ltv.B[0], ltv.C[0]
    assert np.abs(ltv.A - A).max() < 1e-14
    linear = TrackingProblem(
        nominal=DiscreteStateSpace(A=A, B=B, C=C, dt=0.05),
        reference=np.zeros((N, 2)),
        x0=x0,
        input_limits=limits,
        collocation=plan,
    )
    u_qp, x_qp = direct_collocation(linear, plan)
    np.testing.assert_allclose(u, u_qp, atol=1e-6)
    np.testing.assert_allclose(x, x_qp, atol=1e-6)
    if limits is not None:
        assert np.abs(u).max() == pytest.approx(2.5, abs=1e-6)  # the limit is active
        assert np.abs(u).max() <= 2.5 + 1e-8


PENDULUM = {"m": 0.7, "l": 0.6, "b": 0.05, "g": 9.81}


def pendulum_rhs(m, l, b, g):
    """The pendulum written again in numpy, for solve_ivp."""

    def rhs(_t, s, tau):
        theta, omega = s
        return [omega, (tau - b * omega - m * g * l * np.sin(theta)) / (m * l**2)]

    return rhs


def integrate_apart(rhs, u: np.ndarray, x0: np.ndarray, dt: float) -> np.ndarray:
    """States x_0 .. x_N under the ZOH input u, sample by sample, rtol 1e-10."""
    x = [np.asarray(x0, float)]
    for k, u_k in enumerate(u):
        piece = solve_ivp(
            rhs, (k * dt, (k + 1) * dt), x[-1], args=(float(u_k[0]),), rtol=1e-10, atol=1e-12
        )
        x.append(piece.y[:, -1])
    return np.array(x)


def pendulum_model(parameters: dict) -> OdeModel:
    return OdeModel.from_expressions(
        states=["theta", "omega"],
        inputs=["tau"],
        parameters=parameters,
        dynamics={"theta": "omega", "omega": "(tau - b*omega - m*g*l*sin(theta)) / (m*l**2)"},
        outputs={"angle": "theta"},
    )


def test_on_a_pendulum_the_plan_follows_the_nonlinear_dynamics_and_meets_the_waypoints():
    dt, N = 0.04, 75
    nominal = pendulum_model(PENDULUM).discretize(dt)
    x0 = np.array([0.0, 0.0])
    plan = plan_for(N, [0.4, 0.7], [[1.2], [0.5]], [0.2, 0.0])
    problem = TrackingProblem(
        nominal=nominal,
        reference=np.zeros((N, 1)),
        x0=x0,
        input_limits=(-6.0, 6.0),
        collocation=plan,
    )
    u, x = direct_collocation(problem, plan)
    assert u.shape == (N, 1) and x.shape == (N + 1, 2)
    apart = integrate_apart(pendulum_rhs(**PENDULUM), u, x0, dt)
    assert np.abs(apart - x).max() < 1e-6
    for step, position in zip(plan.steps, plan.positions, strict=True):
        assert abs(apart[step, 0] - position[0]) < 1e-6
    assert np.abs(apart[N] - [0.2, 0.0]).max() < 1e-6
    assert np.abs(u).max() <= 6.0 + 1e-8
    # sin(1.2) is 22 % below 1.2: a linear model's plan would miss this swing by far
    small_angle = pendulum_model(PENDULUM)  # same parameters; the check is the dynamics
    assert not small_angle.is_linear


def test_limits_too_tight_for_a_waypoint_are_infeasible():
    dt, N = 0.04, 50
    nominal = pendulum_model(PENDULUM).discretize(dt)
    plan = plan_for(N, [0.5], [[1.5]], [1.5, 0.0])
    # holding 1.5 rad needs m g l sin(1.5) = 4.1 N m: 0.5 N m cannot get there
    problem = TrackingProblem(
        nominal=nominal,
        reference=np.zeros((N, 1)),
        x0=np.zeros(2),
        input_limits=(-0.5, 0.5),
        collocation=plan,
    )
    with pytest.raises(SolverFailure) as failure:
        direct_collocation(problem, plan)
    assert failure.value.status is SolveStatus.INFEASIBLE
    assert str(failure.value).startswith("direct collocation: the solver reported infeasible")


def pendulum_config(controller: dict, limits=(-8.0, 8.0)) -> dict:
    equations = {
        "kind": "ode",
        "states": ["theta", "omega"],
        "inputs": ["tau"],
        "dynamics": {"theta": "omega", "omega": "(tau - b*omega - m*g*l*sin(theta)) / (m*l**2)"},
        "outputs": {"angle": "theta"},
    }
    return {
        "name": "pendulum_dc",
        "dt": 0.04,
        "duration": 3.0,
        "plant": {**equations, "parameters": {**PENDULUM, "m": 0.75, "b": 0.07}},
        "nominal": {**equations, "parameters": PENDULUM},
        "reference": {
            "kind": "waypoints",
            "points": [[0.0], [1.0], [1.0], [0.0]],
            "times": [0.0, 1.0, 2.0, 3.0],
        },
        "input_limits": list(limits),
        "collocation": {
            "waypoints": [
                {"fraction": 1 / 3, "position": [1.0]},
                {"fraction": 2 / 3, "position": [1.0]},
            ]
        },
        "controller": controller,
    }


def test_dc_on_a_nonlinear_model_runs_once_and_keeps_the_planned_outputs():
    cfg = validate(pendulum_config({"kind": "dc"}), "pendulum")
    result = run_experiment(cfg)
    assert result.plant_trials == 1, result.message
    planned = result.artifacts["planned_y"]
    # the planned outputs are the nominal model's outputs under the input that was run,
    # integrated apart from ilctrack
    apart = integrate_apart(pendulum_rhs(**PENDULUM), result.inputs[0], np.zeros(2), 0.04)
    np.testing.assert_allclose(planned, apart[1:, :1], atol=1e-6)
    assert planned[[24, 49], 0] == pytest.approx([1.0, 1.0], abs=1e-6)  # N/3 and 2N/3
    # the plant is heavier than the model: run open loop, it misses the plan
    assert np.abs(result.outputs[0] - planned).max() > 0.01


def test_ilc_qp_from_init_dc_on_a_nonlinear_model_starts_from_the_plan():
    controller = {"kind": "ilc_qp", "init": "dc", "max_iterations": 8, "tolerance": 1e-4}
    dc = run_experiment(validate(pendulum_config({"kind": "dc"}), "pendulum"))
    ilc = run_experiment(validate(pendulum_config(controller), "pendulum"))
    np.testing.assert_array_equal(ilc.inputs[0], dc.inputs[0])
    assert ilc.converged, (ilc.status, ilc.error_history)


def test_a_run_whose_collocation_is_infeasible_says_so_and_runs_no_trial():
    cfg = validate(pendulum_config({"kind": "dc"}, limits=(-0.5, 0.5)), "pendulum")
    result = run_experiment(cfg)
    assert result.status == "solver_failed" and result.solver_status == "infeasible"
    assert "infeasible" in result.message
    assert result.plant_trials == 0 and result.error_history == []


def test_the_same_problem_from_another_config_is_solved_once(monkeypatch):
    import ilctrack.core.collocation as collocation
    import ilctrack.core.collocation_nlp as nlp

    calls = []
    solve_once = nlp._solve
    monkeypatch.setattr(nlp, "_solve", lambda *a: calls.append(1) or solve_once(*a))
    monkeypatch.setattr(collocation, "_SOLVED", {})
    from ilctrack.experiment.build import build_experiment

    problems = [
        build_experiment(validate(pendulum_config(controller), "p")).problem
        for controller in ({"kind": "dc"}, {"kind": "ilc_qp", "init": "dc"})
    ]
    assert problems[0].nominal is not problems[1].nominal
    u1, x1 = direct_collocation(problems[0], problems[0].collocation)
    first = u1.copy()
    u1[0, 0] += 1.0  # the caller's copy: the kept answer stays
    u2, x2 = direct_collocation(problems[1], problems[1].collocation)
    assert len(calls) == 1
    np.testing.assert_array_equal(u2, first)
    # another parameter value is another problem
    other = pendulum_config({"kind": "dc"})
    other["nominal"]["parameters"] = {**PENDULUM, "b": 0.06}
    problem = build_experiment(validate(other, "p")).problem
    u3, _ = direct_collocation(problem, problem.collocation)
    assert len(calls) == 2 and np.abs(u3 - u2).max() > 1e-6
