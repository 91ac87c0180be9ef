"""``kind: ode`` in configs: the paper's setup as equations, a nonlinear plant, bad input.

* The paper's plant and model (eq. 7-10) written as equations are the same experiment as
  the matrix form: Table 1's numbers (ILC-QP 0.4, 0.08, 0.016, 0.0032; MPC 0.1197;
  check-contraction 0.2) to 1e-9, against runs of ``configs/ilc_qp.yaml`` and
  ``configs/mpc.yaml``.
* A nonlinear pendulum plant that is not in the repository: the outputs a run records equal
  an independent integration (scipy's ``solve_ivp``, DOP853, rtol = atol = 1e-12) of the
  plant under the inputs it records, to 1e-6, open loop (ILC) and closed loop (MPC).
* Every bad expression is one line naming the field, exit code 2, from the real CLI.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml
from scipy.integrate import solve_ivp
from typer.testing import CliRunner

import ilctrack
from ilctrack.cli.app import app
from ilctrack.config.load import load_config, validate

runner = CliRunner()


def paper_as_equations(velocity_gain: float) -> dict:
    """Paper eq. 7-10 as kind: ode: positions move at ``velocity_gain`` times the velocity."""
    return {
        "kind": "ode",
        "states": ["px", "vx", "py", "vy"],
        "inputs": ["ax", "ay"],
        "parameters": {"k": velocity_gain},
        "dynamics": {"px": "k*vx", "vx": "ax", "py": "k*vy", "vy": "ay"},
        "outputs": {"x": "px", "y": "py"},
    }


def with_equations(name: str) -> tuple:
    matrix = load_config(f"configs/{name}.yaml")
    data = yaml.safe_load(open(f"configs/{name}.yaml"))
    data["plant"] = paper_as_equations(0.8)
    data["nominal"] = paper_as_equations(1.0)
    return matrix, validate(data, "equations")


@pytest.mark.slow
def test_paper_ilc_qp_as_equations_gives_table_1():
    matrix, equations = with_equations("ilc_qp")
    a, b = ilctrack.run(matrix), ilctrack.run(equations)
    assert np.abs(np.subtract(a.error_history, b.error_history)).max() < 1e-9
    assert b.error_history[:4] == pytest.approx([0.4, 0.08, 0.016, 0.0032], abs=1e-9)
    assert np.abs(a.outputs - b.outputs).max() < 1e-9
    report = ilctrack.check_contraction(equations)
    assert report.paper.norm_2 == pytest.approx(0.2, abs=1e-9)
    assert report.paper.spectral_radius == pytest.approx(0.2, abs=1e-9)


def test_paper_mpc_as_equations_gives_table_1():
    matrix, equations = with_equations("mpc")
    a, b = ilctrack.run(matrix), ilctrack.run(equations)
    assert b.error_history[0] == pytest.approx(0.1197, abs=1e-4)
    assert abs(a.error_history[0] - b.error_history[0]) < 1e-9
    assert np.abs(a.outputs - b.outputs).max() < 1e-9


# -- a nonlinear plant --------------------------------------------------------------

# A pendulum that is not in the repository; the nominal model is its small-angle
# linearisation with a wrong mass and damping (sin(theta) ~ theta).
PLANT = {"m": 0.8, "l": 0.4, "b": 0.07, "g": 9.81}


def pendulum(dynamics_omega: str, parameters: dict) -> dict:
    return {
        "kind": "ode",
        "states": ["theta", "omega"],
        "inputs": ["tau"],
        "parameters": parameters,
        "dynamics": {"theta": "omega", "omega": dynamics_omega},
        "outputs": {"angle": "theta"},
    }


NONLINEAR = "(tau - b*omega - m*g*l*sin(theta)) / (m*l**2)"
SMALL_ANGLE = "(tau - b*omega - m*g*l*theta) / (m*l**2)"


def pendulum_config(controller: dict, **top) -> dict:
    dt, N = 0.02, 100
    t = dt * np.arange(1, N + 1)
    reference = 0.6 * np.sin(np.pi * t / t[-1]) ** 2  # a swing out to 0.6 rad and back
    data = {
        "name": "pendulum",
        "dt": dt,
        "duration": dt * N,
        "plant": pendulum(NONLINEAR, PLANT),
        "nominal": pendulum(SMALL_ANGLE, {**PLANT, "m": 1.0, "b": 0.05}),
        "reference": {"kind": "samples", "values": reference[:, None].tolist()},
        "input_limits": [-50.0, 50.0],
        "controller": {"init": "zeros", **controller}
        if "ilc" in controller["kind"]
        else controller,
    }
    data.update(top)
    return data


def integrate(u: np.ndarray, dt: float, x0=(0.0, 0.0), parameters=PLANT) -> np.ndarray:
    """theta at t = dt ... N dt by solve_ivp under the ZOH input ``u`` ``(N, 1)``."""
    m, l, b, g = (parameters[k] for k in ("m", "l", "b", "g"))
    x = np.asarray(x0, float)
    angles = []
    for uk in u[:, 0]:
        sol = solve_ivp(
            lambda t, s, uk=uk: [s[1], (uk - b * s[1] - m * g * l * np.sin(s[0])) / (m * l**2)],
            (0.0, dt),
            x,
            method="DOP853",
            rtol=1e-12,
            atol=1e-12,
        )
        x = sol.y[:, -1]
        angles.append(x[0])
    return np.array(angles)


def test_nonlinear_plant_under_ilc_matches_an_independent_integration():
    cfg = validate(
        pendulum_config({"kind": "ilc_qp", "max_iterations": 8, "tolerance": 1e-4}), "pendulum"
    )
    result = ilctrack.run(cfg)
    # a linear model of a nonlinear plant: the error still falls (model-inversion ILC)
    assert result.error_history[-1] < 0.1 * result.error_history[0]
    for k in (0, len(result.error_history) - 1):
        recorded = result.outputs[k][:, 0]
        assert np.abs(recorded - integrate(result.inputs[k], cfg.dt)).max() < 1e-6


def test_nonlinear_plant_under_mpc_matches_an_independent_integration():
    cfg = validate(
        pendulum_config({"kind": "mpc", "horizon": 10, "Q": 100.0, "R": 0.01}),
        "pendulum",
    )
    result = ilctrack.run(cfg)
    assert result.error_history[0] < 0.2
    recorded = result.outputs[0][:, 0]
    assert np.abs(recorded - integrate(result.inputs[0], cfg.dt)).max() < 1e-6


def test_noise_stays_on_the_nonlinear_plant():
    disturbance = {"measurement_noise": {"sigma": 0.01}}
    cfg = validate(
        pendulum_config({"kind": "ilc_qp", "max_iterations": 2}, disturbance=disturbance, seed=3),
        "pendulum",
    )
    result = ilctrack.run(cfg)
    recorded = result.outputs[0][:, 0]
    clean = integrate(result.inputs[0], cfg.dt)
    assert 0.005 < np.std(recorded - clean) < 0.02  # the noise is there, at its sigma
    assert result.noise_free_error_history is not None


def test_check_contraction_of_a_nonlinear_model_is_local_and_exact_at_rest(tmp_path):
    """Linearised at rest (trial 0's input is zero), the pendulum is a linear oscillator
    whose input gain is 1 / (m l^2); with b / m the same for plant and model, G_actual =
    (m_nominal / m_plant) G_nominal exactly, so I - G_a G_n^{-1} = (1 - 0.8) I: every
    figure is 0.2."""
    data = nonlinear_nominal_config(
        "ilc_qp", plant={**PLANT, "m": 1.0, "b": 0.075}, nominal={**PLANT, "m": 0.8, "b": 0.06}
    )
    report = ilctrack.check_contraction(validate(data, "pendulum"))
    assert report.system == "linearisation"
    assert report.paper.norm_2 == pytest.approx(0.2, abs=1e-9)
    assert report.paper.norm_inf == pytest.approx(0.2, abs=1e-9)
    assert report.paper.spectral_radius == pytest.approx(0.2, abs=1e-9)
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(data))
    out = runner.invoke(app, ["check-contraction", str(path)])
    assert out.exit_code == 0, out.output
    text = " ".join(out.output.split())
    assert "monotonic convergence of ilc_qp: guaranteed" in text
    assert "linearised, local" in text and "a local statement" in text
    # a nonlinear plant under a linear model: the plant's linearisation, the same figures
    data["nominal"] = pendulum(SMALL_ANGLE, {**PLANT, "m": 0.8, "b": 0.06})
    report = ilctrack.check_contraction(validate(data, "pendulum"))
    assert report.paper.norm_2 == pytest.approx(0.2, abs=1e-9)


def test_local_criterion_predicts_the_first_update_for_small_errors():
    """The local figure is the first update's contraction for a reference near trial 0's
    trajectory: with a 0.01 rad swing, ||e_1||_2 / ||e_0||_2 <= ||I - G_a G_n^{-1}||_2
    (and not far below it for this mismatch)."""
    data = nonlinear_nominal_config("ilc_qp", max_iterations=1, norm="2")
    data["reference"]["points"] = [[0.0], [0.01], [0.01], [0.0]]
    cfg = validate(data, "pendulum")
    bound = ilctrack.check_contraction(cfg).paper.norm_2
    errors = ilctrack.run(cfg).error_history
    assert 0.0 < bound < 1.0
    assert errors[1] / errors[0] <= bound * (1 + 1e-3)
    assert errors[1] / errors[0] > 0.3 * bound


# -- bad input: one line naming the field, exit 2 -------------------------------------


def broken(where: str, change) -> dict:
    data = copy.deepcopy(pendulum_config({"kind": "ilc_qp"}))
    change(data[where])
    return data


BAD = {
    "unknown name": (
        broken("plant", lambda m: m["dynamics"].update(omega="(tau - b*omgea) / m")),
        "plant.dynamics.omega: unknown name 'omgea' (did you mean 'omega'?) at column 10",
    ),
    "syntax error": (
        broken("nominal", lambda m: m["dynamics"].update(omega="tau -* 2")),
        "nominal.dynamics.omega: syntax error at column 6",
    ),
    "missing state": (
        broken("plant", lambda m: m["dynamics"].pop("omega")),
        "plant.dynamics: no equation for the state omega",
    ),
    "extra state": (
        broken("plant", lambda m: m["dynamics"].update(omegaa="0")),
        "plant.dynamics.omegaa: 'omegaa' is not a state (did you mean 'omega'?)",
    ),
    "wrong arity": (
        broken("plant", lambda m: m["dynamics"].update(omega="sin(theta, 2)")),
        "plant.dynamics.omega: sin() takes 1 argument, got 2",
    ),
    "code, not an expression": (
        broken("plant", lambda m: m["dynamics"].update(omega="__import__('os').getcwd()")),
        "plant.dynamics.omega: ",
    ),
    "non-finite value at x0": (
        broken("plant", lambda m: m["dynamics"].update(omega="log(theta)")),
        "plant.dynamics.omega: its value at x0 = [0.0, 0.0] (u = 0) is not finite",
    ),
    "non-finite derivative at x0": (
        broken("nominal", lambda m: m["dynamics"].update(omega="sqrt(theta) + tau")),
        "nominal.dynamics.omega: its derivative at x0 = [0.0, 0.0] (u = 0) is not finite",
    ),
    "output uses an input": (
        broken("plant", lambda m: m["outputs"].update(angle="theta + tau")),
        "plant.outputs.angle: an output may not use the input 'tau'",
    ),
    "parameter not a number": (
        broken("plant", lambda m: m["parameters"].update(m="heavy")),
        "plant.parameters.m: input should be a valid number",
    ),
    "unknown key": (
        broken("plant", lambda m: m.update(dynamic={})),
        "plant.dynamic: unknown key; did you mean 'dynamics'?",
    ),
    "a name declared twice": (
        broken("plant", lambda m: m["parameters"].update(theta=1.0)),
        "plant.parameters: 'theta' is declared twice (also in states)",
    ),
    "dimensions differ": (
        broken("nominal", lambda m: m["outputs"].update(speed="omega")),
        "nominal: must have the plant's dimensions",
    ),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_ode_config_is_one_line_and_exit_2(case, tmp_path):
    data, fragment = BAD[case]
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    out = runner.invoke(app, ["validate", str(path)])
    assert out.exit_code == 2, out.output
    lines = [line for line in out.output.splitlines() if line.strip()]
    assert len(lines) == 1, out.output
    assert f"{path}: {fragment}" in lines[0], lines[0]
    assert "Traceback" not in out.output


# -- learning on the linearisation of a nonlinear nominal model ------------------------


def nonlinear_nominal_config(kind: str, plant=PLANT, nominal=None, **controller) -> dict:
    """The pendulum of PLANT learning on a nonlinear nominal model (mass and damping wrong
    unless ``nominal`` says otherwise), tracking a swing to 0.7 rad."""
    nominal = {**PLANT, "m": 0.95, "b": 0.09} if nominal is None else nominal
    data = pendulum_config({"kind": kind, "max_iterations": 20, "tolerance": 1e-5, **controller})
    data["plant"] = pendulum(NONLINEAR, plant)
    data["nominal"] = pendulum(NONLINEAR, nominal)
    data["reference"] = {
        "kind": "waypoints",
        "points": [[0.0], [0.7], [0.7], [0.0]],
        "times": [0.0, 0.6, 1.4, 2.0],
    }
    return data


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["ilc_qp", "ilc_norm_optimal"])
def test_learning_on_the_linearisation_converges_and_matches_solve_ivp(kind):
    extra = {"R": 1e-8} if kind == "ilc_norm_optimal" else {}
    cfg = validate(nonlinear_nominal_config(kind, **extra), "pendulum")
    assert cfg.nominal.ode_model().is_linear is False
    result = ilctrack.run(cfg)
    errors = result.error_history
    assert result.converged, (result.status, errors)
    assert errors[-1] < 1e-5
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False)), errors  # monotone
    for k in (0, len(errors) - 1):
        recorded = result.outputs[k][:, 0]
        assert np.abs(recorded - integrate(result.inputs[k], cfg.dt)).max() < 1e-6


def test_exact_nonlinear_model_is_inverted_in_one_update():
    """ILC-QP's constraint y_n(u_k + du) = y_n(u_k) + e_k solved on the model by Newton
    steps: with the plant as its own model, the first update meets the reference."""
    data = nonlinear_nominal_config("ilc_qp", nominal=PLANT, tolerance=1e-10)
    result = ilctrack.run(validate(data, "pendulum"))
    assert result.converged and len(result.error_history) == 2
    assert result.error_history[1] < 1e-10
    assert result.diagnostics["constraint_residual"][0] < 1e-10
    assert result.diagnostics["model_newton_steps"][0] >= 2  # nonlinear: more than one step


def test_model_inversion_meets_its_constraint_and_is_one_step_for_a_linear_model():
    from ilctrack.experiment.build import build_experiment

    problem = build_experiment(validate(nonlinear_nominal_config("ilc_qp"), "p")).problem
    rng = np.random.default_rng(2)
    u = 0.5 * rng.standard_normal((problem.N, 1))
    e = 0.05 * np.sin(np.linspace(0, 3, problem.N))[:, None]
    du, residual, steps = problem.invert_nominal(u, e)
    y = lambda v: problem.nominal.simulate(v, problem.x0)[1]  # noqa: E731
    assert np.abs(y(u + du) - y(u) - e).max() < 1e-9 * np.abs(e).max()
    assert residual < 1e-10 and steps >= 2
    # the single linearised step is not this (the model is nonlinear) ...
    one_step = problem.G_at(u).solve(e.reshape(-1)).reshape(-1, 1)
    assert np.abs(one_step - du).max() > 1e-6
    # ... and on an LTI model the inversion is G^{-1} e in one step
    linear = nonlinear_nominal_config("ilc_qp")
    linear["nominal"] = pendulum(SMALL_ANGLE, {**PLANT, "m": 0.95, "b": 0.09})
    lti = build_experiment(validate(linear, "p")).problem
    du, residual, steps = lti.invert_nominal(u, e)
    assert steps == 1
    assert np.abs(du.reshape(-1) - lti.G.solve(e.reshape(-1))).max() < 1e-12


def test_g_at_is_the_derivative_of_the_nominal_lifted_map():
    from ilctrack.experiment.build import build_experiment

    cfg = validate(nonlinear_nominal_config("ilc_qp"), "pendulum")
    problem = build_experiment(cfg).problem
    assert problem.linearised
    rng = np.random.default_rng(5)
    u = rng.standard_normal((problem.N, 1))
    du = rng.standard_normal((problem.N, 1))
    G = problem.G_at(u)
    model = problem.nominal
    h = 1e-6
    plus = model.simulate(u + h * du, problem.x0)[1]
    minus = model.simulate(u - h * du, problem.x0)[1]
    directional = ((plus - minus) / (2 * h)).reshape(-1)
    assert np.abs(G.matvec(du.reshape(-1)) - directional).max() < 1e-6 * np.abs(directional).max()
    assert problem.G_at(u) is G  # the last linearisation is kept


@pytest.mark.parametrize(
    "change, fragment",
    [
        # mpc and init: dc run on a nonlinear model
        # (tests/test_nonlinear_mpc.py, tests/test_nonlinear_collocation.py)
        (
            {"controller": {"kind": "ilc_qp", "init": "zeros", "solver": "osqp"}},
            "controller.solver: ILC-QP on a nonlinear nominal model",
        ),
    ],
)
def test_what_a_nonlinear_nominal_model_refuses(change, fragment, tmp_path):
    data = nonlinear_nominal_config("ilc_qp")
    data.update(change)
    path = tmp_path / "n.yaml"
    path.write_text(yaml.safe_dump(data))
    out = runner.invoke(app, ["validate", str(path)])
    assert out.exit_code == 2, out.output
    assert fragment in out.output and len(out.output.strip().splitlines()) == 1, out.output


@pytest.mark.slow
def test_worked_example_converges():
    cfg = load_config("configs/pendulum_ilc_qp.yaml")
    result = ilctrack.run(cfg)
    assert result.converged
    assert result.error_history[-1] < 1e-4
    # each error below half the one before (measured: 0.21 ... 0.44)
    errors = result.error_history
    assert all(b < a / 2 for a, b in zip(errors, errors[1:], strict=False)), errors


# -- the two-link arm (configs/arm_ilc_qp.yaml): definitions, MIMO, tanh friction -------


def arm_rhs(parameters: dict):
    """The arm of configs/arm_ilc_qp.yaml written again in numpy, for solve_ivp."""
    m1, m2, l1, l2, g, b, fc, v0 = (
        parameters[k] for k in ("m1", "m2", "l1", "l2", "g", "b", "fc", "v0")
    )
    kp1, kd1, kp2, kd2, qh = (parameters.get(k, 0.0) for k in ("kp1", "kd1", "kp2", "kd2", "qh"))

    def rhs(s, tau):
        q1, q2, w1, w2 = s
        M = np.array(
            [
                [(m1 + m2) * l1**2 + m2 * l2**2 + 2 * m2 * l1 * l2 * np.cos(q2),
                 m2 * l2**2 + m2 * l1 * l2 * np.cos(q2)],
                [m2 * l2**2 + m2 * l1 * l2 * np.cos(q2), m2 * l2**2],
            ]
        )  # fmt: skip
        hc = m2 * l1 * l2 * np.sin(q2)
        coriolis = np.array([-hc * (2 * w1 * w2 + w2**2), hc * w1**2])
        gravity = np.array(
            [(m1 + m2) * g * l1 * np.cos(q1) + m2 * g * l2 * np.cos(q1 + q2),
             m2 * g * l2 * np.cos(q1 + q2)]
        )  # fmt: skip
        friction = b * np.array([w1, w2]) + fc * np.tanh(np.array([w1, w2]) / v0)
        # the joint servo (PD about the hanging pose qh, elbow straight), when the arm has one
        servo = np.array(
            [-kp1 * (q1 - qh) - kd1 * w1, -kp2 * q2 - kd2 * w2]
        )  # fmt: skip
        acc = np.linalg.solve(M, tau + servo - coriolis - gravity - friction)
        return [w1, w2, acc[0], acc[1]]

    return rhs


@pytest.mark.slow
def test_arm_converges_under_ilc_qp_and_matches_solve_ivp():
    cfg = load_config("configs/arm_ilc_qp.yaml")
    result = ilctrack.run(cfg)
    errors = result.error_history
    assert result.converged and errors[-1] < 1e-3 and len(errors) <= 11, errors
    rhs = arm_rhs(cfg.plant.parameters)
    u = result.inputs[-1]
    x = np.asarray(cfg.x0, float)
    angles = []
    for k in range(u.shape[0]):
        sol = solve_ivp(
            lambda t, s, uk=u[k]: rhs(s, uk), (0.0, cfg.dt), x, method="DOP853",
            rtol=1e-12, atol=1e-12,
        )  # fmt: skip
        x = sol.y[:, -1]
        angles.append(x[:2])
    assert np.abs(result.outputs[-1] - np.array(angles)).max() < 1e-6


def test_definitions_are_fields_of_their_own():
    data = yaml.safe_load(open("configs/arm_ilc_qp.yaml"))
    data["plant"]["definitions"]["M22"] = "m2*l2**2 + payload"
    with pytest.raises(ValueError, match=r"plant\.definitions\.M22: unknown name 'payload'"):
        validate(data, "arm")
    data = yaml.safe_load(open("configs/arm_ilc_qp.yaml"))
    data["plant"]["outputs"]["joint1"] = "q1 + 1e-12*r1"  # r1 holds tau1
    with pytest.raises(
        ValueError, match=r"plant\.outputs\.joint1: an output may not use the input 'tau1'"
    ):
        validate(data, "arm")
    data = yaml.safe_load(open("configs/arm_ilc_qp.yaml"))
    data["plant"]["definitions"]["q1"] = "0"
    with pytest.raises(ValueError, match=r"plant\.definitions: 'q1' is declared twice"):
        validate(data, "arm")


def test_operator_and_dense_linearisations_give_the_same_learning():
    """Above the dense size the LTV G is simulated (norm-optimal: conjugate gradients on
    G^T Q G + R); forced here on a short trial, it must learn what the dense G learns.
    (R = 1e-3 keeps G^T Q G + R well enough conditioned that CG's residual tolerance of
    1e-10 bounds the input's error: measured 1e-8 relative; at R = 1e-6 it is 8e-6.)"""
    results = {}
    for representation in ("lifted", "operator"):
        data = nonlinear_nominal_config("ilc_norm_optimal", max_iterations=3, R=1e-3)
        data["nominal"]["representation"] = representation
        results[representation] = ilctrack.run(validate(data, "pendulum"))
    dense, operator = results["lifted"], results["operator"]
    assert np.abs(dense.inputs - operator.inputs).max() < 1e-6 * np.abs(dense.inputs).max()
    gradient = nonlinear_nominal_config("ilc_gradient", max_iterations=4)
    errors = ilctrack.run(validate(gradient, "pendulum")).error_history
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False)), errors
