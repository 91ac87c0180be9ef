"""check-contraction judges the configured law: its verdict and exit code agree with what
the law's error does when it is run, on plants that are not in the repository (an
oscillator with 20 % gain and 30 % damping mismatch, a first-order lag, random MIMO
plants)."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.criterion.contraction import (
    GUARANTEED,
    NOT_APPLICABLE,
    NOT_GUARANTEED,
    check_contraction,
)
from ilctrack.experiment.runner import run_experiment
from tests.conftest import discretize, make_config, make_law, one_update, random_plant

N = 40
DT = 0.05


def oscillator(gain: float, zeta: float, w: float = 2 * np.pi) -> dict:
    """G(s) = gain w^2 / (s^2 + 2 zeta w s + w^2), position output."""
    return {"A": [[0, 1], [-w * w, -2 * zeta * w]], "B": [[0], [gain * w * w]], "C": [[1, 0]]}


def lag(a: float, b: float) -> dict:
    """G(s) = b / (s + a): its sampled G has a positive real symbol, so P-type ILC with a
    small gain contracts in the 2-norm."""
    return {"A": [[-a]], "B": [[b]], "C": [[1.0]]}


REFERENCE = {
    "kind": "samples",
    "values": [[float(np.sin(np.pi * t / 2) ** 2)] for t in DT * np.arange(1, N + 1)],
}
MISMATCH = dict(plant=oscillator(1.2, 0.39), nominal=oscillator(1.0, 0.3), x0=[0, 0])
LAG = dict(plant=lag(4.0, 4.8), nominal=lag(5.0, 5.0), x0=[0])
LOOP = {
    "init": "zeros",
    "norm": "2",
    "tolerance": 1e-12,
    "max_iterations": 8,
    "growth_window": 0,
    "divergence_factor": 1e12,
}


def config_data(controller: dict, setup: dict = MISMATCH) -> dict:
    """A config mapping: the paper's layout with this plant, reference and controller."""
    from ilctrack.paper.configs import paper_config

    data = paper_config("ilc_qp")
    del data["signals"]
    data.update(
        controller=controller,
        reference=REFERENCE,
        dt=DT,
        duration=N * DT,
        input_limits=None,
        **setup,
    )
    return data


def config(controller: dict, setup: dict = MISMATCH, loop: bool = True):
    from ilctrack.config.load import validate

    return validate(config_data({**LOOP, **controller} if loop else controller, setup), "test")


LINEAR_LAWS = [
    ({"kind": "ilc_qp"}, MISMATCH),
    ({"kind": "ilc_qp", "learning_gain": 0.5}, MISMATCH),
    ({"kind": "ilc_lqr", "Q": 1.0, "R": 1e-6}, MISMATCH),
    ({"kind": "ilc_norm_optimal"}, MISMATCH),
    ({"kind": "ilc_gradient"}, MISMATCH),
    ({"kind": "ilc_pd", "kp": 2.0}, LAG),  # guaranteed
    ({"kind": "ilc_pd", "kp": 5.0}, MISMATCH),  # 2-norm 7.1, spectral radius 0.73
    ({"kind": "ilc_pd", "kp": 50.0}, MISMATCH),  # 2-norm 76, spectral radius 1.7: diverges
    ({"kind": "ilc_pd", "kp": 0.0, "kd": 40.0}, MISMATCH),  # D-type, spectral radius 1.17
    ({"kind": "ilc_pd", "kp": 0.8, "lead": 3}, MISMATCH),  # non-causal: a general eigensolve
    ({"kind": "ilc_fir", "taps": [1.0, 0.5, -0.5], "lead": 1}, LAG),
    ({"kind": "ilc_fir", "taps": [30.0, -10.0], "lead": 2}, MISMATCH),
    ({"kind": "ilc_norm_optimal", "S": 1e-3}, MISMATCH),  # on the input: floor, not zero
    ({"kind": "mpc_ilc", "mpc": {"kind": "mpc", "horizon": 10}}, MISMATCH),
]


def law_id(case) -> str:
    return "-".join(f"{k}={v}" for k, v in case[0].items() if k != "mpc")


@pytest.mark.parametrize("case", LINEAR_LAWS, ids=law_id)
def test_the_verdict_is_the_configured_laws_and_the_run_agrees(case):
    controller, setup = case
    loop = dict(LOOP)
    if controller["kind"] == "mpc_ilc":
        loop.pop("init")  # trial 0 is plain MPC
    cfg = config({**loop, **controller}, setup, loop=False)
    report = check_contraction(cfg)
    law = report.law_operator
    assert law is not None and law.norm_2 is not None
    assert report.guaranteed == (law.norm_2 < 1)
    assert report.exit_code == (GUARANTEED if law.norm_2 < 1 else NOT_GUARANTEED)
    result = run_experiment(cfg)
    e = np.asarray(result.error_history)
    if report.signal == "input":
        # the change of the input is what contracts (an input cost or a Q-filter)
        u = result.inputs.reshape(len(e), -1)
        e = np.linalg.norm(np.diff(u, axis=0), axis=1)
    if report.guaranteed:
        # monotone: ||e_{k+1}||_2 <= ||M||_2 ||e_k||_2 at every trial
        assert np.all(e[1:] <= law.norm_2 * e[:-1] * (1 + 1e-7) + 1e-12), e
    elif law.spectral_radius is not None and law.spectral_radius > 1:
        # a diverging design: the error grows, and exit code 1 says so
        assert e[-1] > 10 * e[0]
    else:
        # 2-norm 1 or more: some error does not fall. The operator, rebuilt here column by
        # column from the law's own update and the simulated plant (not from its declared
        # L), has that 2-norm: its top singular vector, as e_k, gives ||e_{k+1}|| >= ||e_k||
        assert report.signal == "error"
        law_object = make_law(cfg)
        G_a = discretize(cfg.plant, cfg.dt).lifted(cfg.steps)
        n = G_a.shape[0]
        columns = []
        for column in np.eye(n):
            error = column.reshape(cfg.steps, -1)
            du = one_update(law_object, np.zeros((cfg.steps, G_a.shape[1] // cfg.steps)), error)
            columns.append(column - G_a @ du.plan.ravel())
        M = np.column_stack(columns)
        assert np.linalg.norm(M, 2) == pytest.approx(law.norm_2, rel=1e-9)
        worst = np.linalg.svd(M)[2][0]
        assert np.linalg.norm(M @ worst) >= 1 - 1e-12


def test_a_diverging_pd_design_gets_a_non_zero_exit_code(write_config):
    """The issue's case: a PD law with 2-norm far above 1 that diverges, while eq. 47 for
    the same plant and model is below 1 (ILC-QP would converge)."""
    data = config_data({**LOOP, "kind": "ilc_pd", "kp": 50.0})
    result = CliRunner().invoke(app, ["check-contraction", str(write_config(data)), "--json"])
    assert result.exit_code == NOT_GUARANTEED, result.output
    report = json.loads(result.stdout)
    assert report["status"] == "not_guaranteed" and report["guaranteed"] is False
    assert report["law_operator"]["norm_2"] > 1 and report["law_operator"]["spectral_radius"] > 1
    # the paper's figure is kept beside it, and labelled
    assert report["norm_2"] < 1 and report["paper_criterion"]["guaranteed"] is True
    text = CliRunner().invoke(app, ["check-contraction", str(write_config(data))])
    assert text.exit_code == NOT_GUARANTEED
    assert "monotonic convergence of ilc_pd: NOT guaranteed" in text.output
    assert "the paper's criterion (eq. 47)" in text.output


@pytest.mark.parametrize(
    "controller",
    [
        {"kind": "ilc_mf"},
        {"kind": "ilc_constrained"},
        {"kind": "mpc", "horizon": 10, "iterations": 3},
        {"kind": "mpc_offset_free", "horizon": 10, "iterations": 3},
        {"kind": "dc"},
        {"kind": "mpc_ilc", "mpc": {"kind": "mpc", "horizon": 10}, "learning": {"kind": "ilc_mf"}},
    ],
    ids=lambda c: c["kind"] + ("" if "learning" not in c else "-ilc_mf"),
)
def test_a_law_without_a_linear_operator_is_not_applicable(write_config, controller):
    loop = controller["kind"] not in ("mpc", "mpc_offset_free", "dc")
    ctrl = {**LOOP, **controller} if loop else controller
    if controller["kind"] == "mpc_ilc":
        ctrl.pop("init")
    data = {**config_data(ctrl), "input_limits": [-50.0, 50.0]}
    if controller["kind"] == "dc":
        data["collocation"] = {"waypoints": [{"fraction": 0.5, "position": [1.0]}]}
    path = write_config(data)
    result = CliRunner().invoke(app, ["check-contraction", str(path), "--json"])
    assert result.exit_code == NOT_APPLICABLE, result.output
    report = json.loads(result.stdout)
    assert report["status"] == "not_applicable" and report["guaranteed"] is False
    assert report["reason"] and "law_operator" not in report
    text = CliRunner().invoke(app, ["check-contraction", str(path)])
    assert text.exit_code == NOT_APPLICABLE and "not applicable" in text.output


def test_with_a_q_filter_the_input_change_contracts_as_stated():
    """u_{k+1} = Q(u_k + L e_k): the verdict is on Q (I - L G_actual), and the change of the
    input falls at every trial by at least its 2-norm."""
    cfg = config({"kind": "ilc_qp", "q_filter": {"cutoff_hz": 3.0}})
    report = check_contraction(cfg)
    assert report.signal == "input" and report.operator.startswith("Q (I - ")
    assert report.guaranteed
    result = run_experiment(cfg)
    u = result.inputs.reshape(len(result.error_history), -1)
    du = np.linalg.norm(np.diff(u, axis=0), axis=1)
    assert np.all(du[1:] <= report.law_operator.norm_2 * du[:-1] * (1 + 1e-7))


def test_a_learning_gain_scales_the_inverse_laws_operator():
    """gamma on ILC-QP: I - gamma G_a G_n^-1, from eq. 47's Markov path; against the dense
    matrix built here."""
    cfg = config({"kind": "ilc_qp", "learning_gain": 0.5})
    report = check_contraction(cfg)
    G_a = discretize(cfg.plant, DT).lifted(N)
    G_n = discretize(cfg.nominal, DT).lifted(N)
    M = np.eye(N) - 0.5 * G_a @ np.linalg.inv(G_n)
    assert report.law_operator.norm_2 == pytest.approx(np.linalg.norm(M, 2), rel=1e-8)
    assert report.operator == "I - 0.5 G_actual G_nominal^-1"


def test_mimo_pd_spectral_radius_is_that_of_the_diagonal_block():
    """ILC-PD's operator is block lower-triangular Toeplitz, so its eigenvalues are those of
    I - (C B_d)(kp + kd): stated, not ill_conditioned, on random MIMO plants."""
    rng = np.random.default_rng(7)
    for _ in range(3):
        plant = random_plant(rng, 4, 2, 2)
        kp = rng.normal(size=(2, 2)).round(3)
        kd = rng.normal(size=(2, 2)).round(3)
        cfg = make_config(
            "ilc_qp",
            "controller.kind=ilc_pd",
            f"controller.kp={kp.tolist()}",
            f"controller.kd={kd.tolist()}",
            "controller.init=zeros",
            "duration=3.0",
            plant=plant,
            nominal=plant,
            x0=None,
            reference={"kind": "samples", "values": rng.normal(size=(30, 2)).round(3).tolist()},
        )
        report = check_contraction(cfg)
        figure = report.law_operator.figures.spectral_radius
        assert figure.status == "ok", figure
        model = discretize(cfg.plant, cfg.dt)
        block = np.eye(2) - (model.C @ model.B) @ (kp + kd)
        assert figure.value == pytest.approx(np.abs(np.linalg.eigvals(block)).max(), rel=1e-9)


def test_the_issues_mimo_pd_spectral_radius_is_stated():
    cfg = make_config(
        "ilc_qp",
        "controller.kind=ilc_pd",
        "controller.kp=[[1.0,0.2],[0.0,1.5]]",
        "controller.kd=[[2.0,0.0],[0.0,2.0]]",
    )
    figure = check_contraction(cfg).law_operator.figures.spectral_radius
    model = discretize(cfg.plant, cfg.dt)
    block = np.eye(2) - (model.C @ model.B) @ np.array([[3.0, 0.2], [0.0, 3.5]])
    assert figure.status == "ok"
    assert figure.value == pytest.approx(np.abs(np.linalg.eigvals(block)).max(), rel=1e-12)
    assert figure.value == pytest.approx(0.988, abs=1e-9)
