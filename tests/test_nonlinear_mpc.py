"""MPC on a nonlinear nominal model (ilctrack.core.nonlinear_mpc, issue 18).

Each number is derived another way: the LTV condensing against a finite-difference Jacobian
of the model's predicted outputs and against the affine recursion run step by step; the
successive-linearisation MPC on a linear model against the linear condensed MPC; the
successive-linearisation closed loop against the NLP backend (IPOPT) on a pendulum and a
two-link arm that are not in the repository; the NLP on a linear model against the
condensed QP. Bad combinations are one line and exit 2.
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

import ilctrack
from ilctrack.cli.app import app
from ilctrack.config.load import validate
from ilctrack.controllers.mpc import CondensedMPC
from ilctrack.core.models import DiscreteStateSpace
from ilctrack.core.nonlinear import OdeModel
from ilctrack.core.nonlinear_mpc import (
    NonlinearProgramMPC,
    SuccessiveLinearisationMPC,
    jit_compiler,
    ltv_condense,
)
from ilctrack.core.problem import TrackingProblem
from ilctrack.experiment.runner import RunStatus

runner = CliRunner()

# -- models not in the repository --------------------------------------------------------

# a damped pendulum on a cart-free pivot with a cubic spring (Duffing-like), two inputs
DUFFING = OdeModel.from_expressions(
    states=["p", "v", "s"],
    inputs=["f1", "f2"],
    parameters={"k": 2.0, "c": 0.3, "a": 1.5, "tau": 0.2},
    dynamics={"p": "v", "v": "f1 - k*p - a*p**3 - c*v + s", "s": "(f2 - s)/tau + 0.2*sin(p)"},
    outputs={"pos": "p", "mix": "p + 0.5*tanh(s)"},
    field="model",
)


def pendulum(parameters: dict) -> dict:
    return {
        "kind": "ode",
        "states": ["theta", "omega"],
        "inputs": ["tau"],
        "parameters": parameters,
        "dynamics": {
            "theta": "omega",
            "omega": "(tau - b*omega - m*g*l*sin(theta)) / (m*l**2)",
        },
        "outputs": {"angle": "theta"},
    }


def pendulum_mpc(controller: dict, *, limits=(-3.0, 3.0), duration=2.0) -> dict:
    """A pendulum not in the repository (l = 0.7 m, m = 0.6 kg) under MPC on a model with
    the mass 20 % light and the damping wrong, swinging to 1.0 rad (sin is 16 % below)."""
    plant = {"m": 0.6, "l": 0.7, "b": 0.05, "g": 9.81}
    return {
        "name": "pendulum_mpc_test",
        "dt": 0.025,
        "duration": duration,
        "plant": pendulum(plant),
        "nominal": pendulum({**plant, "m": 0.48, "b": 0.08}),
        "reference": {
            "kind": "waypoints",
            "points": [[0.0], [1.0], [1.0], [0.2]],
            "times": [0.0, 0.8, 1.4, duration],
        },
        "input_limits": list(limits) if limits is not None else None,
        "controller": {"kind": "mpc", "horizon": 15, "Q": 50.0, "R": 0.02, **controller},
    }


ARM_DEFINITIONS = {
    "M11": "(m1 + m2)*l1**2 + m2*l2**2 + 2*m2*l1*l2*cos(q2)",
    "M12": "m2*l2**2 + m2*l1*l2*cos(q2)",
    "M22": "m2*l2**2",
    "hc": "m2*l1*l2*sin(q2)",
    "r1": "tau1 + hc*(2*w1*w2 + w2**2) - (m1 + m2)*g*l1*cos(q1) - m2*g*l2*cos(q1 + q2)"
    " - b*w1 - fc*tanh(w1/v0)",
    "r2": "tau2 - hc*w1**2 - m2*g*l2*cos(q1 + q2) - b*w2 - fc*tanh(w2/v0)",
    "det": "M11*M22 - M12**2",
}


def arm(parameters: dict, substeps: int | None = None) -> dict:
    model = {
        "kind": "ode",
        "states": ["q1", "q2", "w1", "w2"],
        "inputs": ["tau1", "tau2"],
        "parameters": parameters,
        "definitions": ARM_DEFINITIONS,
        "dynamics": {
            "q1": "w1",
            "q2": "w2",
            "w1": "(M22*r1 - M12*r2) / det",
            "w2": "(M11*r2 - M12*r1) / det",
        },
        "outputs": {"joint1": "q1", "joint2": "q2"},
    }
    if substeps is not None:
        model["substeps"] = substeps
    return model


def arm_mpc(controller: dict, duration: float = 0.6) -> dict:
    """The arm of configs/arm_ilc_qp.yaml with other links, masses and friction (not in the
    repository), from a bent pose, the model's payload 25 % light; substeps fixed at 8 so
    that the NLP reference stays quick."""
    plant = {"m1": 0.8, "m2": 0.9, "l1": 0.45, "l2": 0.35, "g": 9.81}
    plant |= {"b": 0.15, "fc": 0.2, "v0": 0.1}
    nominal = {**plant, "m2": 0.675, "b": 0.1, "fc": 0.1}
    return {
        "name": "arm_mpc_test",
        "dt": 0.01,
        "duration": duration,
        "plant": arm(plant, substeps=8),
        "nominal": arm(nominal, substeps=8),
        "x0": [-1.2, 0.3, 0.0, 0.0],
        "reference": {
            "kind": "waypoints",
            "points": [[-1.2, 0.3], [-0.9, 0.6], [-0.9, 0.6]],
            "times": [0.0, 0.35, duration],
        },
        "input_limits": [-12.0, 12.0],
        "controller": {"kind": "mpc", "horizon": 12, "Q": 100.0, "R": 0.001, **controller},
    }


# -- the LTV condensing -------------------------------------------------------------------


def predicted_outputs(model, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
    """The model's outputs over the horizon under ``U`` ``(H, m)``, flattened."""
    return model.simulate(U, x0)[1].reshape(-1)


@pytest.mark.parametrize("seed", [0, 1])
def test_condensing_is_the_jacobian_of_the_predicted_outputs(seed):
    rng = np.random.default_rng(seed)
    model = DUFFING.discretize(0.05, substeps=6)
    H = 9
    policy = SuccessiveLinearisationMPC(
        model, reference=np.zeros((H, 2)), x0=np.zeros(3), horizon=H, Q=np.eye(2), R=np.eye(2)
    )
    x0 = rng.normal(scale=0.8, size=3)
    ub = rng.normal(scale=1.5, size=(H, 2))
    xb = policy.rollout(x0, ub)  # a consistent trajectory: the model's own from x0
    Gamma, y_free, Gamma_x, x_free = ltv_condense(*policy.linearisation(xb, ub), x0)
    # the affine model is exact at the point it was made
    assert np.abs(Gamma @ ub.reshape(-1) + y_free - predicted_outputs(model, x0, ub)).max() < 1e-12
    states = model.simulate(ub, x0)[0][1:].reshape(-1)
    assert np.abs(Gamma_x @ ub.reshape(-1) + x_free - states).max() < 1e-12
    # Gamma against central differences of the nonlinear prediction, column by column
    eps = 1e-6
    fd = np.empty_like(Gamma)
    for j in range(H * 2):
        step = np.zeros(H * 2)
        step[j] = eps
        plus = predicted_outputs(model, x0, (ub.reshape(-1) + step).reshape(H, 2))
        minus = predicted_outputs(model, x0, (ub.reshape(-1) - step).reshape(H, 2))
        fd[:, j] = (plus - minus) / (2 * eps)
    assert np.abs(Gamma - fd).max() < 1e-7 * max(1.0, np.abs(Gamma).max())
    blocks = Gamma.reshape(H, 2, H, 2)
    assert all(np.all(blocks[t, :, i] == 0) for t in range(H) for i in range(t + 1, H))


def test_condensing_of_a_shifted_trajectory_is_the_affine_recursion():
    """Along a trajectory that is not the model's (the shifted prediction, measured x0
    elsewhere), the condensed prediction is the LTV recursion with its residuals c_t, d_t
    run step by step."""
    rng = np.random.default_rng(7)
    model = DUFFING.discretize(0.05, substeps=4)
    H, n, m = 6, 3, 2
    policy = SuccessiveLinearisationMPC(
        model, reference=np.zeros((H, 2)), x0=np.zeros(n), horizon=H, Q=np.eye(2), R=np.eye(2)
    )
    xb, ub = rng.normal(size=(H, n)), rng.normal(size=(H, m))
    A, B, c, C, d = policy.linearisation(xb, ub)
    # each stage's residuals make it exact at its own point
    for t in range(H):
        x_next = model.step(xb[t], ub[t])
        assert np.allclose(A[t] @ xb[t] + B[t] @ ub[t] + c[t], x_next, atol=1e-12)
        assert np.allclose(C[t] @ x_next + d[t], model.output(x_next), atol=1e-12)
    x0, U = rng.normal(size=n), rng.normal(size=(H, m))
    Gamma, y_free, _, _ = ltv_condense(A, B, c, C, d, x0)
    x, y = x0, []
    for t in range(H):
        x = A[t] @ x + B[t] @ U[t] + c[t]
        y.append(C[t] @ x + d[t])
    assert np.abs(Gamma @ U.reshape(-1) + y_free - np.concatenate(y)).max() < 1e-12


# -- on a linear model: the linear MPC ------------------------------------------------------


def linear_problem(rng, limits):
    """A random stable continuous plant (3 states, 2 inputs, 2 outputs), ZOH at 0.1 s."""
    from ilctrack.core.models import StateSpace

    A = rng.normal(size=(3, 3))
    A -= (np.max(np.linalg.eigvals(A).real) + 0.5) * np.eye(3)
    model = StateSpace(A=A, B=rng.normal(size=(3, 2)), C=rng.normal(size=(2, 3))).discretize(0.1)
    t = model.dt * np.arange(1, 61)
    reference = np.column_stack([np.sin(t), 0.5 * np.cos(2 * t)])
    x0 = np.array([0.4, -0.3, 0.2])
    return TrackingProblem(nominal=model, reference=reference, x0=x0, input_limits=limits)


def closed_loop(policy, model: DiscreteStateSpace, x0, N: int):
    policy.reset()
    x, inputs = np.array(x0, float), []
    for k in range(N):
        u = policy(k, x)
        inputs.append(u)
        x = model.A @ x + model.B @ u
    return np.array(inputs)


@pytest.mark.parametrize("limits", [None, (-0.4, 0.4)])
@pytest.mark.parametrize("seed", [3, 4])
def test_on_a_linear_model_successive_linearisation_is_the_linear_mpc(seed, limits):
    rng = np.random.default_rng(seed)
    problem = linear_problem(rng, limits)
    Q, R = np.diag([3.0, 1.0]), np.diag([0.2, 0.05])
    linear = CondensedMPC(problem, horizon=8, Q=Q, R=R)
    forced = SuccessiveLinearisationMPC(
        problem.nominal,
        reference=problem.reference,
        x0=problem.x0,
        horizon=8,
        Q=Q,
        R=R,
        input_limits=limits,
    )
    u_linear = closed_loop(linear, problem.nominal, problem.x0, problem.N)
    u_forced = closed_loop(forced, problem.nominal, problem.x0, problem.N)
    assert np.abs(u_forced - u_linear).max() < 1e-9
    if limits is not None:
        assert forced.qp_solves > 0  # the bounds did bind: DAQP was exercised


@pytest.mark.slow
def test_nlp_on_a_linear_model_is_the_linear_mpc():
    rng = np.random.default_rng(5)
    problem = linear_problem(rng, (-0.4, 0.4))
    Q, R = np.diag([3.0, 1.0]), np.diag([0.2, 0.05])
    linear = CondensedMPC(problem, horizon=8, Q=Q, R=R)
    nlp = NonlinearProgramMPC(
        problem.nominal,
        reference=problem.reference,
        x0=problem.x0,
        horizon=8,
        Q=Q,
        R=R,
        input_limits=problem.input_limits,
    )
    N = 30
    u_linear = closed_loop(linear, problem.nominal, problem.x0, N)
    u_nlp = closed_loop(nlp, problem.nominal, problem.x0, N)
    assert np.abs(u_nlp - u_linear).max() < 1e-6


# -- successive linearisation against the NLP, on plants not in the repository ----------------


def run_both(data: dict, passes: int):
    out = {}
    for backend in ("nlp", "condensed"):
        controller = {"backend": backend, "iterations": 1}
        if backend == "condensed":
            controller["passes"] = passes
        cfg = validate({**data, "controller": {**data["controller"], **controller}}, "t")
        result = ilctrack.run(cfg)
        assert result.status == RunStatus.MAX_ITERATIONS or result.status.value == "completed"
        out[backend] = result
    return out["condensed"], out["nlp"]


# Measured (this file's plants, max |y_SL - y_NLP| over the trial): the pendulum 8.9e-5 rad
# with one pass, 6.5e-8 with two, 5.2e-10 with three; the arm (the bounds active, tanh
# friction) 5.8e-4 rad with one pass, 1.0e-4 with three, 5.6e-7 with eight, 3.5e-10 with 20
# (Gauss-Newton converges linearly there). Asserted with a margin (docs/nonlinear.md).
@pytest.mark.slow
@pytest.mark.parametrize(("passes", "tolerance"), [(1, 2e-4), (3, 1e-8)])
def test_successive_linearisation_follows_the_nlp_on_a_pendulum(passes, tolerance):
    sl, nlp = run_both(pendulum_mpc({}), passes)
    assert np.abs(sl.outputs[0] - nlp.outputs[0]).max() < tolerance
    low, high = -3.0, 3.0
    assert nlp.inputs[0].max() > high - 1e-6  # the bound binds: the QP and IPOPT both hold it
    assert sl.inputs[0].min() >= low - 1e-9 and sl.inputs[0].max() <= high + 1e-9


@pytest.mark.slow
@pytest.mark.parametrize(("passes", "tolerance"), [(1, 1.5e-3), (20, 1e-8)])
def test_successive_linearisation_follows_the_nlp_on_a_two_link_arm(passes, tolerance):
    sl, nlp = run_both(arm_mpc({}), passes)
    assert np.abs(sl.outputs[0] - nlp.outputs[0]).max() < tolerance


# -- the run: statuses, the worked example, bad input -----------------------------------------


@pytest.mark.parametrize("backend", ["condensed", "nlp"])
def test_an_escaping_plant_ends_the_run_with_a_status(backend):
    """A plant whose state escapes under the MPC (an unstable plant the model thinks is
    stable): the run ends with a status (diverged; or solver_failed, if IPOPT fails first
    on the escaping state) and the trials so far, never a traceback."""
    data = pendulum_mpc({"backend": backend}, limits=None)
    data["plant"]["dynamics"]["omega"] = "40*omega + 100*theta**3 + tau"
    result = ilctrack.run(validate(data, "t"))
    assert result.status in (RunStatus.DIVERGED, RunStatus.SOLVER_FAILED)
    if backend == "condensed":
        assert result.status == RunStatus.DIVERGED
    # its figures draw without a warning (no finite error to scale the log axis on)
    import warnings

    from matplotlib.figure import Figure

    from ilctrack.plots.runs import plot_run

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for figure in plot_run(result).values():
            assert isinstance(figure, Figure)
            figure.canvas.draw()


def test_worked_example_numbers():
    """configs/pendulum_mpc.yaml, the numbers quoted in docs/nonlinear.md."""
    result = ilctrack.run(ilctrack.load_config("configs/pendulum_mpc.yaml"))
    assert result.error_history[0] == pytest.approx(0.010580, abs=1e-6)
    assert result.error_history[1] == result.error_history[0]  # MPC does not learn


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        ({"backend": "cvxpy"}, "controller.backend: cvxpy solves the MPC of a linear model"),
        ({"passes": 3, "backend": "nlp"}, "controller.passes: only the successive"),
    ],
)
def test_bad_combinations_are_one_line_and_exit_2(change, fragment, tmp_path):
    data = pendulum_mpc(change)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    out = runner.invoke(app, ["validate", str(path)])
    assert out.exit_code == 2, out.output
    lines = [line for line in out.output.splitlines() if line.strip()]
    assert len(lines) == 1 and fragment in lines[0], out.output
    assert "Traceback" not in out.output


def test_passes_on_a_linear_model_are_refused():
    out = runner.invoke(app, ["validate", "configs/mpc.yaml", "--set", "controller.passes=2"])
    assert out.exit_code == 2, out.output
    assert "controller.passes: only the successive" in out.output
    assert len(out.output.strip().splitlines()) == 1, out.output


@pytest.mark.skipif(jit_compiler() is None, reason="no C compiler for CasADi's JIT")
def test_the_compiled_linearisation_gives_the_same_run():
    plain = ilctrack.run(validate(pendulum_mpc({"iterations": 1}, duration=1.6), "t"))
    compiled = ilctrack.run(
        validate(pendulum_mpc({"iterations": 1, "jit": True}, duration=1.6), "t")
    )
    assert np.abs(compiled.outputs[0] - plain.outputs[0]).max() < 1e-10


def test_jit_on_a_linear_model_is_refused():
    out = runner.invoke(app, ["validate", "configs/mpc.yaml", "--set", "controller.jit=true"])
    assert out.exit_code == 2, out.output
    assert "controller.jit: only the successive" in out.output
    assert len(out.output.strip().splitlines()) == 1, out.output


# -- the extended Kalman filter -----------------------------------------------------------


def test_the_extended_kalman_filter_on_a_linear_model_is_the_kalman_filter():
    """A linear model written as equations (its RK4 step is linear: A, B constant): the EKF
    started at the steady-state covariance gives the steady-state filter's estimates."""
    from ilctrack.core.observers import (
        ExtendedKalmanEstimator,
        KalmanEstimator,
        kalman_gain,
    )

    model = OdeModel.from_expressions(
        states=["a", "b", "c"],
        inputs=["u"],
        parameters={"k": 1.3},
        dynamics={"a": "b", "b": "-k*a - 0.4*b + c + u", "c": "-2*c + 0.5*u"},
        outputs={"y1": "a + 0.2*c", "y2": "b"},
        field="model",
    ).discretize(0.1, substeps=5)
    rng = np.random.default_rng(11)
    A, B = (np.asarray(M) for M in model._step_jacobians(np.zeros(3), np.zeros(1)))
    C = np.asarray(model._output_jacobian(np.zeros(3)))
    W, V = np.diag([0.02, 0.01, 0.03]), np.diag([0.005, 0.002])
    L, P = kalman_gain(A, C, W, V)
    z0 = rng.normal(size=3)
    kf = KalmanEstimator(A, B, C, L, z0)
    # step 0 has no measurement: start from the steady-state posterior covariance
    ekf = ExtendedKalmanEstimator(model, W, V, (np.eye(3) - L @ C) @ P, z0)
    worst, measurement = 0.0, None
    for _ in range(60):
        a, b = kf.correct(measurement), ekf.correct(measurement)
        worst = max(worst, float(np.abs(a - b).max()))
        u = rng.normal(size=1)
        kf.predict(a, u)
        ekf.predict(b, u)
        measurement = rng.normal(size=2)
    assert worst < 1e-12
    assert np.abs(ekf.P - P).max() < 1e-12 * np.abs(P).max()  # P stays at the fixed point


def test_output_feedback_on_an_exact_model_is_the_state_feedback_mpc():
    """Plant = nominal model, no noise, the estimator started at the true x0: every
    innovation is zero, so the EKF's estimate is the state and the output-feedback MPC
    runs the state-feedback trajectory (to rounding)."""
    data = pendulum_mpc({"iterations": 1}, duration=1.6)
    data["nominal"] = data["plant"]
    state = ilctrack.run(validate(data, "t"))
    observer = {"process_noise": 1e-3, "measurement_noise": 1e-4}
    data["controller"] = {**data["controller"], "observer": observer}
    output = ilctrack.run(validate(data, "t"))
    assert np.abs(output.outputs[0] - state.outputs[0]).max() < 1e-10


def test_output_feedback_on_an_unobservable_linearisation_is_refused(tmp_path):
    data = pendulum_mpc({"observer": {"process_noise": 1e-3, "measurement_noise": 1e-3}})
    for model in ("plant", "nominal"):  # y = theta^2: dh/dx = 0 at rest, hanging
        data[model]["outputs"] = {"angle": "theta**2"}
    path = tmp_path / "unobservable.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    out = runner.invoke(app, ["validate", str(path)])
    assert out.exit_code == 2, out.output
    lines = [line for line in out.output.splitlines() if line.strip()]
    assert (
        len(lines) == 1 and "controller.observer: the nominal model's linearisation is " in lines[0]
    )
    assert "unobservable" in lines[0] and "step 0" in lines[0], lines[0]


def test_mpc_ilc_with_the_nlp_backend_is_refused():
    out = runner.invoke(
        app,
        ["validate", "configs/mpc_ilc.yaml", "--set", "controller.mpc.backend=nlp"],
    )
    assert out.exit_code == 2, out.output
    assert "controller.mpc.backend: mpc_ilc learns on the closed loop" in out.output
    assert len(out.output.strip().splitlines()) == 1, out.output


# -- mpc_ilc on a nonlinear nominal model: the closed loop's linearisation ---------------------


def mpc_ilc_pendulum(learning: dict, duration: float = 2.0, **mpc) -> dict:
    data = pendulum_mpc({}, limits=(-6.0, 6.0), duration=duration)
    inner = {"kind": "mpc", "horizon": 15, "Q": 50.0, "R": 0.02, **mpc}
    data["controller"] = {
        "kind": "mpc_ilc",
        "mpc": inner,
        "learning": learning,
        "max_iterations": 6,
        "tolerance": 1e-5,
    }
    return data


def closed_loop_problem(data: dict):
    from ilctrack.controllers import mpc_ilc
    from ilctrack.experiment.build import build_experiment

    cfg = validate(data, "t")
    experiment = build_experiment(cfg)
    loop = mpc_ilc.feedback(cfg.controller, experiment.problem)
    return mpc_ilc.learned_problem(experiment.problem, loop), experiment.problem


def linear_ode_and_its_lti():
    """A linear oscillator as a DiscreteOde (RK4, the nonlinear path) and the LTI model of
    that very discrete map (its Jacobians, constant): the two paths' common ground."""
    model = OdeModel.from_expressions(
        states=["a", "b"],
        inputs=["u"],
        parameters={"k": 2.0},
        dynamics={"a": "b", "b": "-k*a - 0.3*b + u"},
        outputs={"y": "a"},
        field="model",
    ).discretize(0.05, substeps=4)
    A, B = (np.asarray(M) for M in model._step_jacobians(np.zeros(2), np.zeros(1)))
    C = np.asarray(model._output_jacobian(np.zeros(2)))
    return model, DiscreteStateSpace(A=A, B=B, C=C, dt=0.05)


def test_closed_loop_linearisation_on_a_linear_model_is_the_linear_closed_loop():
    """A linear model as a DiscreteOde under the successive-linearisation MPC: its
    closed loop's LTV model is the LTI closed loop of the MPC's first-move gain
    (ilctrack.core.closed_loop), whatever the feedforward (no bound active)."""
    from ilctrack.core.closed_loop import LinearMPC
    from ilctrack.core.closed_loop import closed_loop as lti_closed_loop
    from ilctrack.core.nonlinear_mpc import ClosedLoopModel
    from ilctrack.core.qp import CondensedQP

    model, lti = linear_ode_and_its_lti()
    N, H = 40, 10
    Q, R = np.array([[20.0]]), np.array([[0.1]])
    reference = np.sin(np.linspace(0, 3, N))[:, None]
    policy = SuccessiveLinearisationMPC(
        model, reference=reference, x0=np.zeros(2), horizon=H, Q=Q, R=R
    )
    cl = ClosedLoopModel(model, policy)
    rng = np.random.default_rng(2)
    ltv = cl.linearise(rng.normal(size=(N, 1)), np.array([0.3, -0.1]))
    K = CondensedQP(lti, H, Q, R, None).gains(1)[1]
    expected = lti_closed_loop(lti, LinearMPC(K))
    assert np.abs(ltv.A - expected.A).max() < 1e-9
    assert np.abs(ltv.B - expected.B).max() < 1e-12
    assert np.abs(ltv.C - expected.C).max() < 1e-12


@pytest.mark.slow
def test_closed_loop_linearisation_is_near_the_finite_difference_jacobian():
    """On the nonlinear pendulum the closed loop's lifted LTV operator is a first-order
    model (the MPC's linearisation point, which moves with the past states, is held fixed):
    measured 0.22 % from central differences of the closed-loop simulation in the 2-norm."""
    from ilctrack.core.ltv import ltv_lifted_operator

    inner, _ = closed_loop_problem(mpc_ilc_pendulum({"kind": "ilc_norm_optimal"}, 1.6))
    model, N = inner.nominal, inner.N
    f = 0.3 * np.random.default_rng(0).normal(size=(N, 1))
    G = ltv_lifted_operator(model.linearise(f, inner.x0), "lifted").matrix
    eps, fd = 1e-6, np.empty((N, N))
    for j in range(N):
        step = np.zeros((N, 1))
        step[j] = eps
        plus = model.simulate(f + step, inner.x0)[1]
        minus = model.simulate(f - step, inner.x0)[1]
        fd[:, j] = ((plus - minus) / (2 * eps)).reshape(-1)
    assert np.linalg.norm(G - fd, 2) < 0.01 * np.linalg.norm(fd, 2)


@pytest.mark.slow
@pytest.mark.parametrize("learning", ["ilc_qp", "ilc_norm_optimal"])
def test_mpc_ilc_on_a_nonlinear_model_learns_below_plain_mpc(learning):
    """Measured: MPC alone 0.0294 rad; ILC-QP 0.0026, 4.4e-4, 9.4e-5, 1.9e-5, 4.0e-6
    (converged at 1e-5), norm-optimal to 3.0e-5 in 6 updates."""
    result = ilctrack.run(validate(mpc_ilc_pendulum({"kind": learning}), "t"))
    errors = result.error_history
    assert errors[0] == pytest.approx(0.029441, abs=1e-5)  # trial 0: plain MPC
    assert errors[-1] < 5e-5
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False)), errors


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        ({"observer": {"process_noise": 1e-3}}, "controller.mpc.observer: mpc_ilc on a"),
        ({"backend": "nlp"}, "controller.mpc.backend: mpc_ilc learns on the closed loop"),
        ({"kind": "mpc_offset_free"}, "controller.mpc.kind: on a nonlinear nominal model"),
    ],
)
def test_what_mpc_ilc_on_a_nonlinear_model_refuses(change, fragment, tmp_path):
    data = mpc_ilc_pendulum({"kind": "ilc_norm_optimal"}, **change)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    out = runner.invoke(app, ["validate", str(path)])
    assert out.exit_code == 2, out.output
    lines = [line for line in out.output.splitlines() if line.strip()]
    assert len(lines) == 1 and fragment in lines[0], out.output


def test_mpc_ilc_on_a_nonlinear_model_learns_with_ilc_lqr_on_the_linearisation():
    """ILC-LQR recomputes its gain from each update's linearisation (of the closed loop
    under the successive-linearisation MPC here): every trial's error below the one
    before, from MPC alone's 0.029 rad."""
    result = ilctrack.run(validate(mpc_ilc_pendulum({"kind": "ilc_lqr"}), "t"))
    errors = np.asarray(result.error_history)
    assert errors[0] == pytest.approx(0.0294, abs=1e-4)
    assert np.all(np.diff(errors) < 0), errors


# -- offset-free MPC on a nonlinear nominal model ------------------------------------------------


def test_nonlinear_offset_free_on_a_linear_model_is_the_linear_offset_free_mpc():
    """A linear model as a DiscreteOde, forced through the nonlinear path (EKF on the
    input-disturbance model, Newton targets, successive linearisation) against the linear
    mpc_offset_free (steady-state Kalman filter, pinv targets, the condensed QP with an
    input target), on a plant with a constant input disturbance: the same inputs."""
    from ilctrack.controllers import mpc_offset_free

    model, lti = linear_ode_and_its_lti()
    N = 60
    reference = np.where(np.arange(N) < 20, 0.2, 0.5)[:, None]
    x0 = np.array([0.1, 0.0])
    params = mpc_offset_free.Config(horizon=8, Q=20.0, R=0.1)
    inputs = []
    for nominal in (model, lti):
        problem = TrackingProblem(nominal=nominal, reference=reference, x0=x0, input_limits=None)
        policy = mpc_offset_free.mpc_loop(params, problem).policy()
        policy.reset()
        x, measurement, u = x0.copy(), None, []
        for k in range(N):
            u.append(policy(k, measurement))
            x = lti.A @ x + lti.B @ (u[-1] + 0.3)  # the plant: a constant input disturbance
            measurement = lti.C @ x
        inputs.append(np.array(u))
    assert np.abs(inputs[0] - inputs[1]).max() < 1e-9


def offset_free_pendulum(kind: str) -> dict:
    data = pendulum_mpc({"iterations": 1, "kind": kind}, limits=(-6.0, 6.0), duration=4.0)
    data["reference"] = {
        "kind": "waypoints",
        "points": [[0.0], [0.8], [0.8]],
        "times": [0.0, 1.0, 4.0],
    }
    if kind == "mpc_offset_free":
        data["controller"]["observer"] = {"process_noise": 1e-4, "measurement_noise": 1e-4}
    return data


@pytest.mark.slow
def test_nonlinear_offset_free_mpc_removes_the_offset_of_a_wrong_mass():
    """The pendulum held at 0.8 rad with the model's mass 20 % light: plain MPC keeps an
    offset (measured 0.0142 rad), offset-free MPC's estimated input disturbance removes it
    (measured 1.1e-6 rad at the end, 3 s after the move)."""
    plain = ilctrack.run(validate(offset_free_pendulum("mpc"), "t"))
    free = ilctrack.run(validate(offset_free_pendulum("mpc_offset_free"), "t"))
    assert abs(plain.outputs[0][-1, 0] - 0.8) > 1e-2
    assert abs(free.outputs[0][-1, 0] - 0.8) < 1e-5


def test_nonlinear_offset_free_refuses_an_output_disturbance(tmp_path):
    data = offset_free_pendulum("mpc_offset_free")
    data["controller"]["disturbance_model"] = "output"
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    out = runner.invoke(app, ["validate", str(path)])
    assert out.exit_code == 2, out.output
    assert "controller.disturbance_model: on a nonlinear nominal model" in out.output
    assert len(out.output.strip().splitlines()) == 1, out.output


def test_check_contraction_of_mpc_on_a_nonlinear_model_is_not_applicable():
    out = runner.invoke(app, ["check-contraction", "configs/pendulum_mpc.yaml"])
    assert out.exit_code == 4, out.output
    assert "Traceback" not in out.output


def test_check_contraction_of_mpc_ilc_on_a_nonlinear_model_is_one_line(tmp_path):
    path = tmp_path / "mpc_ilc.yaml"
    path.write_text(yaml.safe_dump(mpc_ilc_pendulum({"kind": "ilc_norm_optimal"})))
    out = runner.invoke(app, ["check-contraction", str(path)])
    assert out.exit_code == 2, out.output
    assert "check-contraction is not computed for mpc_ilc on a nonlinear model" in out.output
    assert len(out.output.strip().splitlines()) == 1, out.output


# -- the compiled step (a nominal model built compile: true) ---------------------------------
# One compiled CasADi Function returns the condensed QP (W, g), the predicted-state matrices
# and the unconstrained minimiser; it must give the numpy path's numbers (linearisation,
# ltv_condense, qp_terms, solve_box_qp) to rounding.

needs_gcc = pytest.mark.skipif(jit_compiler() is None, reason="no C compiler (gcc)")


@pytest.fixture(scope="module")
def compile_cache(tmp_path_factory):
    """One private compile cache for this module's tests (a library is built once)."""
    return tmp_path_factory.mktemp("compiled")


def test_the_compiled_cholesky_solve_is_numpys(compile_cache):
    """_cholesky_solve written out in SX against numpy's solve on a random positive definite
    W (seed not in the repository); NaN when W has a negative eigenvalue."""
    import casadi as ca

    from ilctrack.core.nonlinear_mpc import _cholesky_solve

    rng = np.random.default_rng(7301)
    size = 7
    M = rng.normal(size=(size, size))
    W, g = M @ M.T + 0.1 * np.eye(size), rng.normal(size=size)
    Ws, gs = ca.SX.sym("W", size, size), ca.SX.sym("g", size)
    solve = ca.Function("solve", [Ws, gs], [_cholesky_solve(Ws, gs)])
    got = np.asarray(solve(W, g)).reshape(-1)
    assert np.abs(got - np.linalg.solve(W, g)).max() < 1e-12 * np.abs(got).max()
    indefinite = W - 2 * np.linalg.eigvalsh(W).max() * np.outer(M[:, 0], M[:, 0]) / (
        M[:, 0] @ M[:, 0]
    )
    assert np.isnan(np.asarray(solve(indefinite, g))).any()


def closed_loop_on_the_model(policy, model, x0, steps, offset=None, target=None):
    """Inputs ``(steps, m)`` of ``policy.plan`` run on ``model`` itself from ``x0``."""
    x, inputs = np.asarray(x0, float), []
    for k in range(steps):
        U = policy.plan(k, x, input_offset=offset, input_target=target)
        inputs.append(U[0])
        x = model.step(x, U[0])
    return np.array(inputs)


@needs_gcc
@pytest.mark.slow
@pytest.mark.parametrize("limits", [None, (-0.6, 0.9)])
def test_the_compiled_step_gives_the_numpy_steps_inputs(limits, compile_cache, monkeypatch):
    """The three-state, two-input DUFFING model (not in the repository) under the
    successive-linearisation MPC with a dense Q, 2 passes, an input offset and an input
    target: the closed-loop inputs with the compiled step equal the numpy path's to 1e-9,
    without bounds and with bounds that become active (DAQP in both paths)."""
    monkeypatch.setenv("ILCTRACK_CACHE_DIR", str(compile_cache))
    H, N = 6, 40
    rng = np.random.default_rng(4412)
    reference = np.column_stack(
        [0.8 * np.sin(np.linspace(0, 3, N)), 0.4 * np.cos(np.linspace(0, 2, N))]
    )
    M = rng.normal(size=(2, 2))
    Q, R = M @ M.T * 10 + np.eye(2), np.diag([0.05, 0.02])
    x0 = np.array([0.3, -0.2, 0.1])
    offset, target = np.array([0.05, -0.1]), rng.normal(scale=0.1, size=(H, 2))
    runs, gains = [], []
    for compiled in (False, True):
        model = DUFFING.discretize(0.1, substeps=3, compiled=compiled)
        policy = SuccessiveLinearisationMPC(
            model, reference=reference, x0=x0, horizon=H, Q=Q, R=R, input_limits=limits, passes=2
        )
        assert (policy._compiled_step is not None) == compiled
        inputs = closed_loop_on_the_model(policy, model, x0, N, offset, target)
        runs.append((inputs, policy.qp_solves, policy.last_prediction))
        gains.append(policy.first_move_gain())  # mpc_ilc's closed loop asks for it
    (plain, plain_qps, plain_pred), (fast, fast_qps, fast_pred) = runs
    assert np.abs(gains[1] - gains[0]).max() < 1e-9 * max(1.0, np.abs(gains[0]).max())
    assert np.abs(fast - plain).max() < 1e-9 * max(1.0, np.abs(plain).max())
    assert fast_qps == plain_qps
    assert (plain_qps > 0) == (limits is not None)  # the bounds are active somewhere
    for a, b in zip(plain_pred, fast_pred, strict=True):
        assert np.abs(a - b).max() < 1e-9


def compiled_and_not(data: dict, cache, monkeypatch) -> tuple:
    """``data`` run with the nominal model's ``compile`` off and on: the two results."""
    monkeypatch.setenv("ILCTRACK_CACHE_DIR", str(cache))
    results = []
    for compiled in (False, True):
        changed = yaml.safe_load(yaml.safe_dump(data))
        changed["nominal"]["compile"] = compiled
        results.append(ilctrack.run(validate(changed, "t")))
    return tuple(results)


@needs_gcc
@pytest.mark.slow
@pytest.mark.parametrize(
    ("config", "limits"),
    [
        ("configs/pendulum_mpc.yaml", None),  # its limits, not reached
        ("configs/pendulum_mpc.yaml", [-2.5, 2.5]),
        ("configs/arm_mpc.yaml", None),
        ("configs/arm_mpc.yaml", [-9.0, 9.0]),
    ],
)
def test_the_compiled_step_gives_the_same_run_on_the_shipped_configs(
    config, limits, compile_cache, monkeypatch
):
    """configs/pendulum_mpc.yaml and configs/arm_mpc.yaml (shortened to 0.8 s and one
    trial) with ``nominal.compile`` off and on: the same closed-loop inputs to 1e-9, with the
    shipped limits (inactive) and with limits that the MPC holds (active)."""
    data = yaml.safe_load(open(config).read())
    data |= {"duration": 0.8}
    data["reference"]["times"] = [
        t * 0.8 / data["reference"]["times"][-1] for t in data["reference"]["times"]
    ]
    data["controller"]["iterations"] = 1
    if limits is not None:
        data["input_limits"] = limits
    plain, fast = compiled_and_not(data, compile_cache, monkeypatch)
    horizon = data["controller"]["horizon"]
    assert list(compile_cache.glob(f"mpc_step_h{horizon}_*.so"))  # the compiled step ran
    assert plain.status == fast.status == RunStatus.COMPLETED
    scale = max(1.0, np.abs(plain.inputs[0]).max())
    assert np.abs(fast.inputs[0] - plain.inputs[0]).max() < 1e-9 * scale
    if limits is not None:
        assert np.isclose(np.abs(plain.inputs[0]).max(), limits[1])  # a bound was active


@needs_gcc
@pytest.mark.parametrize("kind", ["mpc", "mpc_offset_free"])
@pytest.mark.parametrize("command", ["validate", "run"])
def test_a_compiled_step_that_fails_to_build_is_one_line_naming_nominal_compile(
    tmp_path, monkeypatch, compile_cache, command, kind
):
    """The MPC's compiled step is built when the controller is checked, before any trial: a
    gcc failure there (here forced on that Function alone, the model's own steps
    compiling) is one line naming nominal.compile, exit 2, and no result folder."""
    from ilctrack.core.nonlinear import DiscreteOde

    monkeypatch.setenv("ILCTRACK_CACHE_DIR", str(compile_cache))
    model_compile = DiscreteOde.compile_function

    def failing(self, function):
        if function.name().startswith("mpc_step"):
            raise RuntimeError(f"gcc failed on the model {function.name()}: error: broken")
        return model_compile(self, function)

    monkeypatch.setattr(DiscreteOde, "compile_function", failing)
    data = (
        pendulum_mpc({"iterations": 1}, duration=1.6)
        if kind == "mpc"
        else offset_free_pendulum("mpc_offset_free")
    )
    data["nominal"]["compile"] = True
    path = tmp_path / "compiled.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    monkeypatch.chdir(tmp_path)
    out = runner.invoke(app, [command, str(path), *(["-q"] if command == "run" else [])])
    assert out.exit_code == 2, out.output
    lines = [line for line in out.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "nominal.compile: gcc failed on the model mpc_step" in lines[0]
    assert not (tmp_path / "results").exists() or not any((tmp_path / "results").iterdir())
