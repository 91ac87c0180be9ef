"""The worked nonlinear examples (issue 18), their numbers, and each run's recorded outputs
against an integration of the plant written apart from ilctrack.

* The two-link arm (``configs/arm_*.yaml``): a 1 rad shoulder and 0.8 rad elbow move with a
  30 % payload and friction mismatch. ILC-QP and norm-optimal ILC on the linearisation
  reach 1e-3 rad in 6 updates (7 trials, the issue asks at most 10); model-free ILC is far
  slower. Every trial's recorded outputs equal a numpy rewrite of the arm's equations
  integrated by ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-10) under the recorded
  inputs held over each sample, to 1e-6.
* Why the servo: the same arm without its joint servo, on the same move, does not converge.
* The vehicle (``configs/vehicle_*.yaml``): a unicycle on the paper's circle with the paper's
  0.8 speed mismatch and a steering 10 % strong, from the collocation NLP's plan: ILC-QP
  below 1e-3 m in 10 updates, norm-optimal in 9; with the speed mismatch alone ILC-QP
  contracts by the paper's 0.2 per update. The outputs against solve_ivp of a numpy
  unicycle to 1e-6. The axle's centre as output is refused by ILC-QP (C_t B_t singular)
  and learnt by norm-optimal ILC.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml
from scipy.integrate import solve_ivp

import ilctrack
from ilctrack.config.load import load_config, validate


def arm_rhs(p: dict):
    """The arm of configs/arm_*.yaml in numpy: M(q) qdd = tau + servo - c - gravity - friction,
    point masses m1 at the elbow and m2 at the tip, angles from the horizontal (q2 relative
    to link 1), PD servo about the hanging pose; a textbook two-link manipulator
    (Spong, Hutchinson and Vidyasagar, Robot Modeling and Control, sec. 7.4)."""

    def rhs(_t, s, tau):
        q1, q2, w1, w2 = s
        m1, m2, l1, l2, g = p["m1"], p["m2"], p["l1"], p["l2"], p["g"]
        # positions of the elbow and tip masses, and the Lagrangian's terms written out
        a = m2 * l1 * l2
        M = np.array(
            [[(m1 + m2) * l1**2 + m2 * l2**2 + 2 * a * np.cos(q2), m2 * l2**2 + a * np.cos(q2)],
             [m2 * l2**2 + a * np.cos(q2), m2 * l2**2]]
        )  # fmt: skip
        coriolis = a * np.sin(q2) * np.array([-(2 * w1 * w2 + w2**2), w1**2])
        gravity = g * np.array(
            [(m1 + m2) * l1 * np.cos(q1) + m2 * l2 * np.cos(q1 + q2), m2 * l2 * np.cos(q1 + q2)]
        )
        w = np.array([w1, w2])
        friction = p["b"] * w + p["fc"] * np.tanh(w / p["v0"])
        servo = np.array(
            [-p.get("kp1", 0) * (q1 - p.get("qh", 0)) - p.get("kd1", 0) * w1,
             -p.get("kp2", 0) * q2 - p.get("kd2", 0) * w2]
        )  # fmt: skip
        qdd = np.linalg.solve(M, np.asarray(tau) + servo - coriolis - gravity - friction)
        return [w1, w2, qdd[0], qdd[1]]

    return rhs


def integrate_apart(rhs, u: np.ndarray, x0, dt: float) -> np.ndarray:
    """States x_1 .. x_N under the ZOH input u, sample by sample, DOP853 at rtol 1e-10."""
    x, states = np.asarray(x0, float), []
    for k, u_k in enumerate(u):
        piece = solve_ivp(
            rhs, (k * dt, (k + 1) * dt), x, args=(u_k,), method="DOP853", rtol=1e-10, atol=1e-12
        )
        x = piece.y[:, -1]
        states.append(x)
    return np.array(states)


def assert_outputs_are_the_plant(result, rhs, outputs, trials=None) -> None:
    cfg = result.config
    for k in range(len(result.inputs)) if trials is None else trials:
        states = integrate_apart(rhs, result.inputs[k], cfg.x0, cfg.dt)
        gap = np.abs(result.outputs[k] - outputs(states)).max()
        assert gap < 1e-6, (k, gap)


def arm_angles(states: np.ndarray) -> np.ndarray:
    return states[:, :2]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["arm_ilc_qp", "arm_ilc_norm_optimal"])
def test_the_arm_learns_a_1_rad_move_below_1e_3_rad_in_6_updates(name):
    cfg = load_config(f"configs/{name}.yaml")
    move = np.ptp(cfg.reference.points, axis=0)
    assert move == pytest.approx([1.0, 0.8])  # a move a robot user cares about
    result = ilctrack.run(cfg)
    errors = result.error_history
    # measured: ILC-QP 1, 0.10, 0.011, 0.0045, 0.0026, 0.0013, 6.6e-4;
    # norm-optimal 1, 0.28, 0.027, 0.0037, 0.0027, 0.0013, 6.6e-4
    assert result.converged and result.iterations == 6, errors
    assert errors[-1] < 1e-3 and result.plant_trials <= 10
    assert errors[1] < 0.3 and errors[3] < 0.005, errors
    assert_outputs_are_the_plant(result, arm_rhs(cfg.plant.parameters), arm_angles)


@pytest.mark.slow
def test_model_free_ilc_is_far_slower_on_the_arm():
    cfg = load_config("configs/arm_ilc_mf.yaml")
    result = ilctrack.run(cfg)
    errors = result.error_history
    qp = ilctrack.run(load_config("configs/arm_ilc_qp.yaml"))
    # measured: 0.076 after 10 updates, below 0.01 first at update 77, 0.0025 after 300
    # (602 plant trials); the rounding-sensitive Barzilai-Borwein step (README) moves these
    assert not result.converged and len(errors) == 301
    assert errors[10] > 10 * qp.error_history[-1] and errors[10] > 0.01
    assert 1e-3 < errors[-1] < 0.01
    assert result.plant_trials > 20 * qp.plant_trials
    assert_outputs_are_the_plant(result, arm_rhs(cfg.plant.parameters), arm_angles, [0, 300])


@pytest.mark.slow
def test_without_the_joint_servo_the_1_rad_move_does_not_converge():
    data = yaml.safe_load(open("configs/arm_ilc_qp.yaml"))
    for part in ("plant", "nominal"):
        data[part]["parameters"].update(kp1=0.0, kd1=0.0, kp2=0.0, kd2=0.0)
    data["controller"]["max_iterations"] = (
        6  # measured: 1, 0.76, 1.6, 8.8, 2.9, 2.1, 6.4 (to 12: 19, 8.3, ..., 5.5)
    )
    result = ilctrack.run(validate(data, "arm without servo"))
    assert not result.converged
    assert min(result.error_history[1:]) > 0.01, result.error_history
    servo = validate(yaml.safe_load(open("configs/arm_ilc_qp.yaml")), "arm")
    assert ilctrack.check_contraction(servo).paper.spectral_radius < 0.3


@pytest.mark.slow
def test_mpc_alone_leaves_a_steady_error_on_the_arm_and_mpc_with_ilc_goes_below_it():
    """configs/arm_mpc.yaml: the successive-linearisation MPC on the wrong arm does not
    learn (the same error every trial, well above the tolerance); configs/arm_mpc_ilc.yaml:
    the same MPC with norm-optimal ILC on the linearised closed loop goes below 1e-3 rad.
    The recorded outputs are the arm's (an integration written apart) under the recorded
    inputs, the MPC's torques included."""
    alone = ilctrack.run(load_config("configs/arm_mpc.yaml"))
    errors = alone.error_history
    # measured: 0.0046 rad every trial
    assert errors[0] == errors[1] and 3e-3 < errors[0] < 1e-2, errors
    assert not alone.converged
    learned = ilctrack.run(load_config("configs/arm_mpc_ilc.yaml"))
    errors = learned.error_history
    # measured: 0.0046, 0.0027, 0.0017, 0.0012, 9.4e-4
    assert errors[0] == pytest.approx(alone.error_history[0], rel=1e-9)
    assert learned.converged and learned.iterations <= 6 and errors[-1] < 1e-3, errors
    assert np.all(np.diff(errors) < 0), errors
    for result in (alone, learned):
        rhs = arm_rhs(result.config.plant.parameters)
        assert_outputs_are_the_plant(result, rhs, arm_angles, [0, len(result.inputs) - 1])


def test_the_arm_configs_are_one_arm():
    """Only the name, the comments and the controller differ."""
    arms = [
        yaml.safe_load(open(f"configs/arm_{n}.yaml"))
        for n in ("ilc_qp", "ilc_norm_optimal", "ilc_mf", "mpc", "mpc_ilc")
    ]
    for arm in arms[1:]:
        a, b = copy.deepcopy(arms[0]), copy.deepcopy(arm)
        for d in (a, b):
            d.pop("name"), d.pop("controller")
        assert a == b


# -- the vehicle (configs/vehicle_*.yaml): a unicycle on the paper's circle ---------------


def unicycle_rhs(p: dict):
    """The unicycle in numpy: axle centre (px, py) moving along the heading at the wheels'
    speed, the heading turning at the steering's rate."""

    def rhs(_t, s, u):
        heading = s[2]
        speed, steer = u
        return [
            p["speed_gain"] * speed * np.cos(heading),
            p["speed_gain"] * speed * np.sin(heading),
            p["steer_gain"] * steer,
        ]

    return rhs


def look_ahead(d: float):
    return lambda states: (
        states[:, :2] + d * np.column_stack([np.cos(states[:, 2]), np.sin(states[:, 2])])
    )


@pytest.mark.slow
def test_the_vehicle_follows_the_paper_circle_under_ilc_qp_from_the_collocation_plan():
    cfg = load_config("configs/vehicle_ilc_qp.yaml")
    result = ilctrack.run(cfg)
    errors = result.error_history
    # measured: 0.76, 0.33, 0.2, 0.11, 0.051, 0.02, 0.014, 0.0055, 0.0026, 0.0017, 6.2e-4
    assert result.converged and result.iterations == 10, errors
    # check-contraction along trial 0 (local): 2-norm 0.85 < 1, so the error falls at every
    # trial near that trajectory, and it does at every trial of the run
    report = ilctrack.check_contraction(cfg)
    assert report.paper.norm_2 == pytest.approx(0.8455, abs=1e-3)
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False)), errors
    np.testing.assert_allclose(result.reference, ilctrack_circle(cfg), atol=1e-12)
    # trial 0 is the collocation NLP's plan on the nominal vehicle, forward all the way
    assert result.inputs[0][:, 0].min() > -1e-6
    p = cfg.plant.parameters
    assert_outputs_are_the_plant(result, unicycle_rhs(p), look_ahead(p["d"]))


def ilctrack_circle(cfg):
    """Paper eq. 1-3 computed here: theta = 2 pi (3 s^2 - 2 s^3), s = t / 10."""
    t = cfg.dt * np.arange(1, cfg.steps + 1)
    s = t / cfg.duration
    theta = 2 * np.pi * (3 * s**2 - 2 * s**3)
    return np.column_stack([np.cos(theta) - 1, np.sin(theta)])


@pytest.mark.slow
def test_norm_optimal_ilc_on_the_vehicle():
    result = ilctrack.run(load_config("configs/vehicle_ilc_norm_optimal.yaml"))
    # measured: 0.76, 0.2, 0.12, 0.054, 0.026, 0.0098, 0.0071, 0.0028, 0.0013, 8.7e-4
    assert result.converged and result.iterations == 9, result.error_history


def test_with_the_speed_mismatch_alone_the_vehicle_contracts_as_the_paper_does():
    """Speed at 0.8 of the command leaves the heading's history unchanged, so the plant is
    the model with its speed input scaled by 0.8 and the linearisations agree: ILC-QP's
    error shrinks by 0.2 per update, as Table 1's double integrator's does."""
    cfg = load_config("configs/vehicle_ilc_qp.yaml", overrides=["plant.parameters.steer_gain=1.0"])
    errors = ilctrack.run(cfg).error_history
    ratios = np.divide(errors[1:], errors[:-1])
    assert errors[0] == pytest.approx(0.4, abs=0.01)
    assert np.all(np.abs(ratios - 0.2) < 0.02), ratios


def axle_centre(data: dict) -> dict:
    data = copy.deepcopy(data)
    for part in ("plant", "nominal"):
        data[part]["outputs"] = {"x": "px", "y": "py"}
    data["x0"] = [0.0, 0.0, np.pi / 2]
    data["collocation"]["terminal_state"] = [0.0, 0.0, np.pi / 2 + 2 * np.pi]
    return data


@pytest.mark.slow
def test_ilc_qp_refuses_the_axle_centre_as_output_and_norm_optimal_learns_on_it(tmp_path):
    from typer.testing import CliRunner

    from ilctrack.cli.app import app

    data = axle_centre(yaml.safe_load(open("configs/vehicle_ilc_qp.yaml")))
    path = tmp_path / "axle.yaml"
    path.write_text(yaml.safe_dump(data))
    out = CliRunner().invoke(app, ["validate", str(path)])
    assert out.exit_code == 2, out.output
    assert len(out.output.strip().splitlines()) == 1, out.output
    assert "C_t B_t is singular" in out.output
    data["controller"] = {"kind": "ilc_norm_optimal", "init": "dc", "max_iterations": 12}
    data["controller"]["tolerance"] = 1e-3
    result = ilctrack.run(validate(data, "axle centre"))
    # measured: 0.73, 0.19, 0.085, 0.048, 0.02, 0.01, 0.0056, 0.0023, 0.0013, 6.7e-4
    assert result.converged and result.iterations <= 10, result.error_history
    p = data["plant"]["parameters"]
    assert_outputs_are_the_plant(
        result, unicycle_rhs(p), lambda s: s[:, :2], [0, len(result.inputs) - 1]
    )


# -- everything else, on nonlinear configs unchanged ---------------------------------------


class ArmMachine:
    """The arm as a lab machine, apart from ilctrack: the numpy equations above integrated
    by solve_ivp (DOP853, rtol 1e-10), the input held over each sample."""

    def __init__(self, parameters: dict, x0, dt: float) -> None:
        self.rhs, self.x0, self.dt = arm_rhs(parameters), np.asarray(x0, float), dt
        self.ninputs, self.noutputs, self.trials = 2, 2, 0

    def run(self, u):
        self.trials += 1
        return arm_angles(integrate_apart(self.rhs, np.asarray(u, float), self.x0, self.dt))


@pytest.mark.slow
def test_a_session_on_the_arm_with_a_machine_written_apart_gives_the_run():
    cfg = load_config("configs/arm_ilc_qp.yaml")
    expected = ilctrack.run(cfg)
    session = ilctrack.Session(cfg)
    machine = ArmMachine(cfg.plant.parameters, cfg.x0, cfg.dt)
    while not session.done:
        session.tell(machine.run(session.ask().plan))
    assert session.status == expected.status.value == "converged"
    # the machine integrates to 1e-10, the simulated plant by RK4 (1e-9 apart, measured)
    np.testing.assert_allclose(session.errors, expected.error_history, atol=1e-6)
    result = session.result()
    assert result.plant_trials == expected.plant_trials == machine.trials
    np.testing.assert_allclose(result.inputs[-1], expected.inputs[-1], atol=1e-5)
    # the same machine as a source of ilctrack.run
    sourced = ilctrack.run(cfg, source=ArmMachine(cfg.plant.parameters, cfg.x0, cfg.dt))
    np.testing.assert_allclose(sourced.error_history, expected.error_history, atol=1e-6)


class TracedSource:
    """A plant written in Python with ilctrack.ode_model (traced once by CasADi), run as a
    trial source."""

    def __init__(self, model, dt: float, x0) -> None:
        self.discrete = model.discretize(dt, substeps=10)
        self.x0 = np.asarray(x0, float)
        self.ninputs, self.noutputs, self.trials = model.ninputs, model.noutputs, 0

    def run(self, u):
        self.trials += 1
        return self.discrete.simulate(u, self.x0)[1]


def traced_arm(parameters: dict):
    def f(x, u, p):
        a = p.m2 * p.l1 * p.l2
        c2, s2 = np.cos(x.q2), np.sin(x.q2)
        M11 = (p.m1 + p.m2) * p.l1**2 + p.m2 * p.l2**2 + 2 * a * c2
        M12 = p.m2 * p.l2**2 + a * c2
        M22 = p.m2 * p.l2**2
        r1 = (
            u.tau1 - p.kp1 * (x.q1 - p.qh) - p.kd1 * x.w1 + a * s2 * (2 * x.w1 * x.w2 + x.w2**2)
            - (p.m1 + p.m2) * p.g * p.l1 * np.cos(x.q1) - p.m2 * p.g * p.l2 * np.cos(x.q1 + x.q2)
            - p.b * x.w1 - p.fc * np.tanh(x.w1 / p.v0)
        )  # fmt: skip
        r2 = (
            u.tau2 - p.kp2 * x.q2 - p.kd2 * x.w2 - a * s2 * x.w1**2
            - p.m2 * p.g * p.l2 * np.cos(x.q1 + x.q2) - p.b * x.w2 - p.fc * np.tanh(x.w2 / p.v0)
        )  # fmt: skip
        det = M11 * M22 - M12**2
        return [x.w1, x.w2, (M22 * r1 - M12 * r2) / det, (M11 * r2 - M12 * r1) / det]

    return ilctrack.ode_model(
        f,
        lambda x, p: [x.q1, x.q2],
        states=["q1", "q2", "w1", "w2"],
        inputs=["tau1", "tau2"],
        parameters=parameters,
    )


@pytest.mark.slow
def test_run_with_a_traced_ode_model_plant_as_the_source_is_the_config_plant():
    cfg = load_config("configs/arm_ilc_norm_optimal.yaml")
    expected = ilctrack.run(cfg)
    source = TracedSource(traced_arm(cfg.plant.parameters), cfg.dt, cfg.x0)
    result = ilctrack.run(cfg, source=source)
    np.testing.assert_allclose(result.error_history, expected.error_history, rtol=1e-9)
    np.testing.assert_allclose(result.outputs, expected.outputs, atol=1e-10)
    assert source.trials == expected.plant_trials


@pytest.mark.slow
def test_a_sweep_over_the_pendulum_mass_is_each_run(tmp_path):
    from ilctrack.sweeps.spec import parse_sweep, run_point, tasks

    text = (
        "base: configs/pendulum_ilc_qp.yaml\n"
        "axes:\n  plant.parameters.m: [0.9, 1.2, 2.5]\n"
        "  controller.max_iterations: [6]\n"
    )
    sweep = parse_sweep(text, "sweep.yaml")
    rows = {}
    for task in tasks(sweep):
        m = task.values["plant.parameters.m"]
        row = run_point(task.config)
        single = ilctrack.run(
            load_config(
                "configs/pendulum_ilc_qp.yaml",
                overrides=[f"plant.parameters.m={m}", "controller.max_iterations=6"],
            )
        )
        assert row["status"] == single.status.value
        assert row["final_error"] == single.error_history[-1]
        rows[m] = row
    # the model says m = 1.0, b = 0.1: at m = 1.2 the plant is the model with its input gain
    # 1 / (m l^2) scaled by 1 / 1.2 (b / m equal too), so the local criterion is exactly
    # 1 - 1 / 1.2 (docs/nonlinear.md); elsewhere the damping differs a little (b / m)
    assert rows[1.2]["eq47_spectral_radius"] == pytest.approx(1 / 6, abs=1e-9)
    for m, row in rows.items():
        assert row["eq47_spectral_radius"] == pytest.approx(abs(1 - 1.0 / m), abs=0.01)
    assert rows[1.2]["final_error"] < rows[2.5]["final_error"]


@pytest.mark.slow
def test_the_cli_sweeps_compares_and_exports_nonlinear_configs(tmp_path):
    import json

    from typer.testing import CliRunner

    from ilctrack.cli.app import app

    cli = CliRunner()
    sweep = tmp_path / "sweep.yaml"
    base = "configs/pendulum_ilc_qp.yaml"
    sweep.write_text(
        f"base: {base}\naxes:\n  plant.parameters.m: [1.1, 1.3]\n  controller.max_iterations: [4]\n"
    )
    out = cli.invoke(
        app, ["sweep", str(sweep), "--workers", "1", "--results-dir", str(tmp_path), "--json"]
    )
    assert out.exit_code == 0, out.output
    assert json.loads(out.stdout)["statuses"] == {"max_iterations": 2}, out.stdout
    out = cli.invoke(
        app,
        ["compare", "configs/arm_ilc_qp.yaml", "configs/arm_ilc_norm_optimal.yaml", "--json"],
    )
    assert out.exit_code == 0, out.output
    rows = json.loads(out.stdout)["rows"]
    assert [row["iterations"] for row in rows] == [6, 6], rows
    out = cli.invoke(
        app,
        ["run", "configs/vehicle_ilc_qp.yaml", "-q", "--json", "--results-dir", str(tmp_path)],
    )
    assert out.exit_code == 0, out.output
    folder = json.loads(out.stdout)["folder"]
    out = cli.invoke(app, ["export", folder, "-q", "--out", str(tmp_path / "csv")])
    assert out.exit_code == 0, out.output
    result = ilctrack.run(load_config("configs/vehicle_ilc_qp.yaml"))
    last = np.genfromtxt(tmp_path / "csv" / f"trial-{len(result.inputs) - 1:03d}.csv",
                         delimiter=",", names=True)  # fmt: skip
    np.testing.assert_allclose(last["x"], result.outputs[-1][:, 0], atol=1e-12)
    np.testing.assert_allclose(last["steer"], result.inputs[-1][:, 1], atol=1e-12)


def answer_as_the_arm(config: dict, issued, measured) -> None:
    """The arm as a lab machine behind `ilctrack learn`: read the issued CSV, run it on the
    numpy arm (solve_ivp), write the measured CSV in the format of
    examples/simulated_machine.py (its first line answers the issued file's name and hash)."""
    lines = open(issued).read().splitlines()
    name, digest = lines[0].split("issued:")[1].split()
    table = np.array([[float(v) for v in line.split(",")] for line in lines[2:]])
    t, u = table[:, 0], table[:, 1:]
    dt = float(config["dt"])
    angles = arm_angles(
        integrate_apart(arm_rhs(config["plant"]["parameters"]), u, config["x0"], dt)
    )
    names = [s["name"] for s in config["signals"]["outputs"]]
    rows = [f"# ilctrack answers: {name} {digest}", ",".join(["t", *names])]
    rows += [
        ",".join(repr(float(v)) for v in (tk + dt, *yk)) for tk, yk in zip(t, angles, strict=True)
    ]
    open(measured, "w").write("\n".join(rows) + "\n")


@pytest.mark.slow
def test_a_learn_session_on_the_arm_with_a_machine_written_apart_gives_the_run(tmp_path):
    import json

    from typer.testing import CliRunner

    from ilctrack.cli.app import app

    def cli(*args):
        out = CliRunner().invoke(app, [*map(str, args), "--json"])
        assert out.exit_code == 0, out.output
        return json.loads(out.stdout)

    expected = ilctrack.run(load_config("configs/arm_ilc_qp.yaml"))
    session = tmp_path / "arm"
    issued = cli("learn", "init", "configs/arm_ilc_qp.yaml", "--session", session)
    config = yaml.safe_load((session / "config.yaml").read_text())
    errors = []
    for k in range(len(expected.error_history)):
        measured = tmp_path / f"measured-{k}.csv"
        answer_as_the_arm(config, issued["next"], measured)
        issued = cli("learn", "step", session, "--measured", measured)
        errors.append(issued["error"])
    np.testing.assert_allclose(errors, expected.error_history, atol=1e-6)
    assert cli("learn", "status", session)["status"] == "converged"
