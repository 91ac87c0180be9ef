"""Nonlinear models (ilctrack.core.expressions, nonlinear, ltv): each number derived twice.

The plants here are not in the repository: a pendulum with m = 0.7, l = 0.35, b = 0.05, a
Duffing oscillator, and a two-input coupled system. References: scipy's ``solve_ivp``
(DOP853, rtol = atol = 1e-12) for the integration, ``scipy.signal.cont2discrete`` for the
ZOH matrices, central finite differences for the linearisation, numpy's ``lstsq`` for the
inverse.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ilctrack.core.expressions import parse_expression
from ilctrack.core.ltv import (
    DenseLTVLifted,
    LTVModel,
    SimulatedLTVLifted,
    ltv_lifted_operator,
)
from ilctrack.core.models import StateSpace
from ilctrack.core.nonlinear import OdeModel, ode_model
from ilctrack.core.solve import SolverFailure

PENDULUM = dict(m=0.7, l=0.35, b=0.05, g=9.81)


def pendulum(**parameters) -> OdeModel:
    return OdeModel.from_expressions(
        states=["theta", "omega"],
        inputs=["tau"],
        parameters={**PENDULUM, **parameters},
        dynamics={"theta": "omega", "omega": "(tau - b*omega - m*g*l*sin(theta)) / (m*l**2)"},
        outputs={"angle": "theta"},
    )


def coupled() -> OdeModel:
    """Two inputs, two outputs, four states, nonlinear coupling (not in the repo)."""
    return OdeModel.from_expressions(
        states=["p1", "v1", "p2", "v2"],
        inputs=["f1", "f2"],
        parameters={"k": 2.0, "c": 0.3, "a": 0.5},
        dynamics={
            "p1": "v1",
            "v1": "f1 - k*p1 - c*v1*abs(v1) + a*sin(p2 - p1)",
            "p2": "v2",
            "v2": "f2 - k*tanh(p2) - c*v2 - a*sin(p2 - p1)",
        },
        outputs={"y1": "p1 + 0.1*p2**2", "y2": "p2"},
    )


def reference_integration(rhs, u: np.ndarray, x0: np.ndarray, dt: float) -> np.ndarray:
    """States x_1 ... x_N by solve_ivp, the input held over each sample (ZOH)."""
    x = np.asarray(x0, float)
    out = []
    for k in range(u.shape[0]):
        sol = solve_ivp(
            lambda t, s, uk=u[k]: rhs(s, uk),
            (0.0, dt),
            x,
            method="DOP853",
            rtol=1e-12,
            atol=1e-12,
        )
        x = sol.y[:, -1]
        out.append(x)
    return np.array(out)


# -- expressions ---------------------------------------------------------------------


def test_expression_values_match_python_math():
    import casadi as ca

    x = ca.SX.sym("x")
    y = ca.SX.sym("y")
    text = "-x**2 + atan2(y, x) * max(x, y, 0.5) - min(x, y) / sqrt(abs(y)) + sign(x)*tanh(y)"
    expr = parse_expression(text, {"x": x, "y": y}, "f")
    value = float(ca.Function("e", [x, y], [expr])(0.7, -1.3))
    a, b = 0.7, -1.3
    expected = (
        -(a**2)
        + np.arctan2(b, a) * max(a, b, 0.5)
        - min(a, b) / np.sqrt(abs(b))
        + np.sign(a) * np.tanh(b)
    )
    assert value == pytest.approx(expected, rel=1e-14)
    both = parse_expression("exp(log(x)) + cos(y)**2 + sin(y)**2 + tan(0)", {"x": x, "y": y}, "g")
    assert float(ca.Function("e", [x, y], [both])(2.5, 0.3)) == pytest.approx(3.5, rel=1e-14)


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("omgea + 1", "unknown name 'omgea' (did you mean 'omega'?)"),
        ("theta +* 2", "syntax error at column"),
        ("sin(theta, omega)", "sin() takes 1 argument, got 2"),
        ("atan2(theta)", "atan2() takes 2 arguments, got 1"),
        ("max(theta)", "max() takes two or more arguments, got 1"),
        ("__import__('os')", "unknown function '__import__'"),
        ("theta.real", "an attribute (a.b) is not allowed"),
        ("theta if omega else 0", "if/else is not allowed"),
        ("theta // 2", "operator // is not allowed"),
        ("theta ^ 2", "for a power write **"),
        ("sinh(theta)", "unknown function 'sinh' (did you mean 'sin'?)"),
        ("'text'", "is not a number"),
        ("sin", "sin is a function"),
        ("", "is empty"),
    ],
)
def test_bad_expressions_are_one_line_naming_the_field(text, fragment):
    import casadi as ca

    symbols = {"theta": ca.SX.sym("theta"), "omega": ca.SX.sym("omega")}
    with pytest.raises(ValueError) as info:
        parse_expression(text, symbols, "plant.dynamics.omega")
    message = str(info.value)
    assert message.startswith("plant.dynamics.omega: ")
    assert fragment in message
    assert "\n" not in message


def test_syntax_error_column_points_at_the_error():
    import casadi as ca

    with pytest.raises(ValueError, match=r"column 8 "):
        parse_expression("theta +* 2", {"theta": ca.SX.sym("t")}, "f")


@pytest.mark.parametrize(
    "dynamics, fragment",
    [
        ({"theta": "omega"}, "plant.dynamics: no equation for the state omega"),
        (
            {"theta": "omega", "omega": "0", "omegaa": "1"},
            "plant.dynamics.omegaa: 'omegaa' is not a state (did you mean 'omega'?)",
        ),
    ],
)
def test_missing_or_extra_state(dynamics, fragment):
    with pytest.raises(ValueError, match="^" + re.escape(fragment)):
        OdeModel.from_expressions(
            states=["theta", "omega"],
            inputs=["tau"],
            parameters={},
            dynamics=dynamics,
            outputs={"angle": "theta"},
            field="plant",
        )


def test_output_may_not_use_an_input():
    with pytest.raises(ValueError, match="plant.outputs.angle: an output may not use the input"):
        OdeModel.from_expressions(
            states=["theta"],
            inputs=["tau"],
            parameters={},
            dynamics={"theta": "tau"},
            outputs={"angle": "theta + tau"},
            field="plant",
        )


# -- integration ---------------------------------------------------------------------


def test_pendulum_simulation_matches_solve_ivp():
    model = pendulum()
    p = PENDULUM
    dt, N = 0.02, 150
    rng = np.random.default_rng(7)
    u = 0.3 * np.cumsum(rng.standard_normal((N, 1)), axis=0) * np.sqrt(dt)
    x0 = np.array([0.4, -0.2])
    x, y = model.discretize(dt).simulate(u, x0)

    def rhs(s, uk):
        th, om = s
        return [
            om,
            (uk[0] - p["b"] * om - p["m"] * p["g"] * p["l"] * np.sin(th)) / (p["m"] * p["l"] ** 2),
        ]

    states = reference_integration(rhs, u, x0, dt)
    assert np.abs(x[1:] - states).max() < 1e-9
    assert np.abs(y[:, 0] - states[:, 0]).max() < 1e-9  # y[k] = h(x_{k+1})
    assert x.shape == (N + 1, 2) and y.shape == (N, 1)


def test_two_input_simulation_matches_solve_ivp_and_step():
    model = coupled()
    dt, N = 0.05, 60
    u = np.column_stack([np.sin(0.3 * np.arange(N)), np.cos(0.2 * np.arange(N))])
    x0 = np.array([0.1, 0.0, -0.2, 0.3])
    discrete = model.discretize(dt)
    x, y = discrete.simulate(u, x0)

    def rhs(s, uk):
        p1, v1, p2, v2 = s
        return [
            v1,
            uk[0] - 2 * p1 - 0.3 * v1 * abs(v1) + 0.5 * np.sin(p2 - p1),
            v2,
            uk[1] - 2 * np.tanh(p2) - 0.3 * v2 - 0.5 * np.sin(p2 - p1),
        ]

    states = reference_integration(rhs, u, x0, dt)
    assert np.abs(x[1:] - states).max() < 1e-8
    expected_y = np.column_stack([states[:, 0] + 0.1 * states[:, 2] ** 2, states[:, 2]])
    assert np.abs(y - expected_y).max() < 1e-8
    # the mapped trial equals step-by-step evaluation
    xs = x0.copy()
    for k in range(N):
        xs = discrete.step(xs, u[k])
    assert np.abs(xs - x[-1]).max() < 1e-13


def test_linear_ode_is_recognised_and_gives_the_zoh_matrices():
    A = np.array([[0.0, 1.0], [-4.0, -0.6]])
    B = np.array([[0.0], [2.0]])
    C = np.array([[1.0, 0.5]])
    model = OdeModel.from_expressions(
        states=["q", "v"],
        inputs=["f"],
        parameters={"k": 4.0, "c": 0.6, "g": 2.0},
        dynamics={"q": "v", "v": "-k*q - c*v + g*f"},
        outputs={"y": "q + 0.5*v"},
    )
    assert model.is_linear
    ss = model.state_space()
    assert np.array_equal(ss.A, A) and np.array_equal(ss.B, B) and np.array_equal(ss.C, C)
    dt = 0.1
    exact = StateSpace(A=A, B=B, C=C).discretize(dt)
    # the RK4 linearisation, with enough substeps, is the ZOH of cont2discrete
    ltv = model.discretize(dt, substeps=40).linearise(np.ones((5, 1)), np.array([0.3, 0.0]))
    for t in range(5):
        assert np.abs(ltv.A[t] - exact.A).max() < 1e-10
        assert np.abs(ltv.B[t] - exact.B).max() < 1e-10
        assert np.abs(ltv.C[t] - exact.C).max() == 0
    assert not pendulum().is_linear
    affine = OdeModel.from_expressions(
        states=["q"], inputs=["f"], parameters={}, dynamics={"q": "f + 1"}, outputs={"y": "q"}
    )
    assert not affine.is_linear  # f(0, 0) != 0: not an LTI model


def test_python_api_traces_the_same_model():
    p = PENDULUM

    def f(x, u, par):
        return {
            "omega": (u["tau"] - par.b * x.omega - par.m * par.g * par.l * np.sin(x[0]))
            / (par.m * par.l**2),
            "theta": x.omega,
        }

    traced = ode_model(
        f,
        lambda x, par: [x.theta],
        states=["theta", "omega"],
        inputs=["tau"],
        parameters=p,
        outputs=["angle"],
    )
    u = np.linspace(-1, 1, 40)[:, None]
    x0 = np.array([0.2, 0.1])
    _, y_traced = traced.discretize(0.02, substeps=8).simulate(u, x0)
    _, y_text = pendulum().discretize(0.02, substeps=8).simulate(u, x0)
    assert np.abs(y_traced - y_text).max() < 1e-14
    assert traced.outputs == ("angle",)


def test_python_api_refuses_an_output_with_an_input():
    seen = {}

    def f(x, u, par):
        seen["u"] = u[0]  # an h that closes over an input symbol
        return [u[0]]

    with pytest.raises(ValueError, match="may not depend on the inputs"):
        ode_model(f, lambda x, par: [x[0] + seen["u"]], states=["a"], inputs=["b"])


# -- linearisation and the LTV operator -----------------------------------------------


def lifted_map(discrete, x0):
    return lambda u: discrete.simulate(u, x0)[1].reshape(-1)


@pytest.mark.parametrize("which", ["pendulum", "coupled"])
def test_ltv_operator_is_the_jacobian_of_the_lifted_map(which):
    model = pendulum() if which == "pendulum" else coupled()
    dt, N = 0.05, 25
    discrete = model.discretize(dt)
    rng = np.random.default_rng(3)
    u = rng.standard_normal((N, model.ninputs))
    x0 = 0.3 * rng.standard_normal(model.nstates)
    ltv = discrete.linearise(u, x0)
    G = ltv.lifted()
    F = lifted_map(discrete, x0)
    h = 1e-6
    J = np.empty_like(G)
    flat = u.reshape(-1)
    for j in range(flat.size):
        step = np.zeros_like(flat)
        step[j] = h
        J[:, j] = (F((flat + step).reshape(u.shape)) - F((flat - step).reshape(u.shape))) / (2 * h)
    assert np.abs(G - J).max() < 1e-7 * max(1.0, np.abs(J).max())
    # above the diagonal G is exactly zero (causality)
    m, p = model.ninputs, model.noutputs
    assert np.all(G.reshape(N, p, N, m).transpose(0, 2, 1, 3)[np.triu_indices(N, 1)] == 0)
    # the states and outputs it carries are the simulation's
    x, y = discrete.simulate(u, x0)
    assert np.array_equal(ltv.states, x) and np.array_equal(ltv.outputs, y)
    # A_t and B_t by finite differences of one step
    t = 7
    for i in range(model.nstates):
        e = np.zeros(model.nstates)
        e[i] = h
        col = (discrete.step(x[t] + e, u[t]) - discrete.step(x[t] - e, u[t])) / (2 * h)
        assert np.abs(col - ltv.A[t][:, i]).max() < 1e-7


def random_ltv(N, n, m, p, seed) -> LTVModel:
    rng = np.random.default_rng(seed)
    A = 0.9 * np.eye(n) + 0.1 * rng.standard_normal((N, n, n))
    B = rng.standard_normal((N, n, m))
    C = rng.standard_normal((N, p, n))
    return LTVModel(A=A, B=B, C=C)


@pytest.mark.parametrize("dims", [(3, 1, 1), (4, 2, 2), (5, 3, 2)])
def test_ltv_operators_agree_with_the_dense_matrix(dims):
    n, m, p = dims
    N = 30
    model = random_ltv(N, n, m, p, seed=n + m + p)
    G = model.lifted()
    # the dense matrix by columns of the LTV simulation (a second derivation)
    eye = np.eye(N * m)
    by_simulation = np.column_stack(
        [model.simulate_from_zero(eye[j].reshape(N, m)).reshape(-1) for j in range(N * m)]
    )
    assert np.abs(G - by_simulation).max() < 1e-12 * np.abs(G).max()
    simulated, dense = SimulatedLTVLifted(model), DenseLTVLifted(model)
    rng = np.random.default_rng(11)
    for _ in range(5):
        u = rng.standard_normal(N * m)
        v = rng.standard_normal(N * p)
        Gu = simulated.matvec(u)
        GTv = simulated.rmatvec(v)
        assert np.abs(Gu - G @ u).max() < 1e-10 * np.abs(G @ u).max()
        assert np.abs(GTv - G.T @ v).max() < 1e-10 * np.abs(G.T @ v).max()
        assert v @ Gu == pytest.approx(GTv @ u, rel=1e-10)  # <v, G u> = <G^T v, u>
        assert np.abs(dense.rmatvec(v) - GTv).max() < 1e-10 * np.abs(GTv).max()
    w = rng.standard_normal(N * m)
    r = 0.5
    ns = simulated.normal_solve(w, q=2.0, r=r)
    exact = np.linalg.solve(2.0 * G.T @ G + r * np.eye(N * m), w)
    assert np.abs(ns - exact).max() < 1e-7 * np.abs(exact).max()
    assert np.abs(dense.normal_solve(w, q=2.0, r=r) - exact).max() < 1e-9 * np.abs(exact).max()
    if m == p:
        e = rng.standard_normal(N * p)
        reference = np.linalg.lstsq(G, e, rcond=None)[0]
        for op in (simulated, dense):
            du = op.solve(e)
            assert np.abs(du - reference).max() < 1e-7 * np.abs(reference).max()
            assert np.abs(G @ du - e).max() < 1e-8


def test_singular_first_markov_parameter_is_refused():
    N = 6
    A = np.tile(np.array([[1.0, 0.1], [0.0, 1.0]]), (N, 1, 1))
    B = np.tile(np.array([[0.0], [0.1]]), (N, 1, 1))
    C = np.tile(np.array([[1.0, 0.0]]), (N, 1, 1))
    C[3] = [[0.0, 1.0]]
    model = LTVModel(A=A, B=B, C=C)
    # here D_t = C_t B_t = 0 except at t = 3: refused at t = 0
    for op in (SimulatedLTVLifted(model), DenseLTVLifted(model)):
        with pytest.raises(SolverFailure, match="singular at sample t = 0"):
            op.solve(np.ones(N))
    with pytest.raises(ValueError, match="^nominal: .* singular at sample t = 0"):
        model.markov_check()


def test_representation_picks_the_operator():
    model = random_ltv(10, 2, 1, 1, seed=1)
    assert isinstance(ltv_lifted_operator(model), DenseLTVLifted)
    assert isinstance(ltv_lifted_operator(model, "operator"), SimulatedLTVLifted)
