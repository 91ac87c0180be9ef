"""The criterion of paper eq. 47 against what the iteration actually does."""

import numpy as np
import pytest

from ilctrack.criterion.contraction import check_contraction, iteration_operator, paper_operator
from ilctrack.experiment.runner import run_experiment
from tests.conftest import (
    build,
    discretize,
    make_config,
    make_law,
    random_plant,
    velocity_gain_plant,
)


def test_paper_plant_gives_exactly_the_mismatch_factor():
    report = check_contraction(make_config("ilc_qp"))
    # G_actual = 0.8 G_nominal, so I - G_a G_n^{-1} = 0.2 I.
    assert report.paper.norm_2 == pytest.approx(0.2, abs=1e-9)
    assert report.paper.norm_inf == pytest.approx(0.2, abs=1e-9)
    assert report.paper.spectral_radius == pytest.approx(0.2, abs=1e-9)
    assert report.guaranteed


@pytest.mark.parametrize(
    "gain,status",
    [
        (0.3, "converged"),
        (0.8, "converged"),
        (1.5, "converged"),
        (1.99, "max_iterations"),
        (2.01, "diverged"),  # grows 1 % a trial: sustained growth, seen after 10 trials
        (2.5, "diverged"),
        (3.0, "diverged"),
    ],
)
def test_velocity_gain_sweep_criterion_predicts_the_iteration(gain, status):
    # I - G_a G_n^{-1} = (1 - gain) I: contraction exactly when 0 < gain < 2.
    cfg = make_config(
        "ilc_qp",
        "controller.max_iterations=30",
        "controller.divergence_factor=10",
        plant=velocity_gain_plant(gain),
    )
    report = check_contraction(cfg)
    assert report.paper.norm_2 == pytest.approx(abs(1 - gain), rel=1e-8)
    assert report.paper.spectral_radius == pytest.approx(abs(1 - gain), rel=1e-12)
    assert report.guaranteed == (gain < 2)
    result = run_experiment(cfg)
    history = np.asarray(result.error_history)
    np.testing.assert_allclose(history[1:] / history[:-1], abs(1 - gain), rtol=1e-6)
    assert result.status == status


def first_order(a: float, b: float) -> dict:
    """dx/dt = -a x + b u, y = x: C B_d = b (1 - exp(-a dt)) / a in closed form."""
    return {"A": [[-a]], "B": [[b]], "C": [[1.0]]}


@pytest.mark.parametrize("a_act,b_act,a_nom,b_nom", [(1.0, 2.0, 1.5, 1.0), (0.2, 1.0, 3.0, 4.0)])
def test_spectral_radius_has_the_closed_form_of_the_first_markov_parameter(
    a_act, b_act, a_nom, b_nom
):
    dt = 0.1
    cfg = make_config(
        "ilc_qp",
        "controller.init=zeros",
        plant=first_order(a_act, b_act),
        nominal=first_order(a_nom, b_nom),
        x0=None,
        duration=3.0,
        reference={"kind": "samples", "values": [[0.0]] * 30},
    )
    d_act = b_act * (1 - np.exp(-a_act * dt)) / a_act
    d_nom = b_nom * (1 - np.exp(-a_nom * dt)) / a_nom
    report = check_contraction(cfg)
    assert report.paper.spectral_radius == pytest.approx(abs(1 - d_act / d_nom), rel=1e-12)


def test_mimo_spectral_radius_comes_from_the_diagonal_block_not_from_eigvals():
    rng = np.random.default_rng(7)
    plant, nominal = random_plant(rng, 4, 2, 2), random_plant(rng, 4, 2, 2)
    cfg = make_config("ilc_qp", "duration=3.0", plant=plant, nominal=nominal)
    G_a = discretize(cfg.plant, cfg.dt).lifted(30)
    G_n = discretize(cfg.nominal, cfg.dt).lifted(30)
    M = paper_operator(G_a, G_n)
    # The premise: M is block lower triangular and every diagonal block is the same T,
    # so its eigenvalues are T's (each 30 times over).
    blocks = M.reshape(30, 2, 30, 2).transpose(0, 2, 1, 3)
    scale = np.abs(M).max()
    assert (
        max(np.abs(blocks[i, j]).max() for i in range(30) for j in range(i + 1, 30)) < 1e-9 * scale
    )
    T = blocks[0, 0]
    assert max(np.abs(blocks[i, i] - T).max() for i in range(30)) < 1e-9 * scale
    expected = np.abs(np.linalg.eigvals(T)).max()
    report = check_contraction(cfg)
    assert report.paper.spectral_radius == pytest.approx(expected, rel=1e-9)
    # eigvals of the lifted matrix is far off: a defective eigenvalue of multiplicity 30
    naive = np.abs(np.linalg.eigvals(M)).max()
    assert abs(naive - expected) > 0.1 * expected


def test_monotonic_guarantee_holds_trial_by_trial_for_random_plants():
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(20):
        plant = random_plant(rng, 4, 2, 2)
        A = np.asarray(plant["A"])
        nominal = {**plant, "A": (A * (1 + 0.05 * rng.normal(size=A.shape))).tolist()}
        cfg = make_config(
            "ilc_qp",
            "duration=2.0",
            "controller.init=zeros",
            "controller.norm=2",
            "controller.tolerance=1e-9",
            "controller.max_iterations=8",
            plant=plant,
            nominal=nominal,
        )
        report = check_contraction(cfg)
        if not report.guaranteed:
            continue
        checked += 1
        e = np.asarray(run_experiment(cfg).error_history)
        assert np.all(e[1:] <= report.paper.norm_2 * e[:-1] * (1 + 1e-6) + 1e-12)
    assert checked >= 5


def test_spectral_radius_below_one_but_norm_above_one_gives_transient_growth():
    # A nominal model with the right first Markov block but the wrong damping: the
    # criterion in the 2-norm fails though the spectral radius is small.
    plant = velocity_gain_plant(1.0)
    nominal = {**plant, "A": [[0, 1, 0, 0], [0, -3, 0, 0], [0, 0, 0, 1], [0, 0, 0, -3]]}
    cfg = make_config(
        "ilc_qp",
        "controller.max_iterations=6",
        "controller.divergence_factor=1e12",
        plant=plant,
        nominal=nominal,
    )
    report = check_contraction(cfg)
    assert report.paper.spectral_radius < 0.2 < 1 < report.paper.norm_2
    assert not report.guaranteed
    result = run_experiment(cfg)
    # The run follows e_{k+1} = M e_k exactly, and the error grows at first.
    G_a = discretize(cfg.plant, cfg.dt).lifted(cfg.steps)
    M = paper_operator(G_a, build(cfg)[0].nominal_lifted)
    e = (result.reference - result.outputs[0]).reshape(-1)
    for k in range(1, len(result.error_history)):
        e = M @ e
        assert result.error_history[k] == pytest.approx(np.abs(e).max(), rel=1e-6)
    assert max(result.error_history) > result.error_history[0]


def test_lqr_law_operator_is_reported_and_predicts_its_iteration():
    cfg = make_config("ilc_lqr")
    report = check_contraction(cfg)
    K = make_law(cfg).K
    G_a = discretize(cfg.plant, cfg.dt).lifted(cfg.steps)
    M = iteration_operator(G_a, -K)
    assert report.law_operator.norm_2 == pytest.approx(np.linalg.norm(M, 2), rel=1e-9)
    assert report.law_operator.norm_2 < 1
    # The slowest LQR mode contracts by only 0.99984 per trial: the law shrinks
    # du along G's small singular directions. The paper's error reaches the tolerance in
    # 3 trials because that error barely excites those modes.
    assert 0.999 < report.law_operator.spectral_radius < 1
    assert run_experiment(cfg).iterations == 3


def triple_integrator(gain: float) -> dict:
    """2-D triple integrator, position output: relative degree 3, a sampled zero at -3.73."""
    A = np.zeros((6, 6))
    for axis in (0, 3):
        A[axis, axis + 1], A[axis + 1, axis + 2] = gain, 1.0
    B = np.zeros((6, 2))
    B[2, 0] = B[5, 1] = 1.0
    C = np.zeros((2, 6))
    C[0, 0] = C[1, 3] = 1.0
    return {"A": A.tolist(), "B": B.tolist(), "C": C.tolist()}


@pytest.mark.parametrize("kind", ["ilc_qp", "ilc_lqr"])
def test_an_ill_conditioned_criterion_is_a_status_with_its_own_exit_code(write_config, kind):
    # cond(G_nominal) ~ 5e62: no figure of I - G_a G_n^{-1} is computable from the data, so
    # none is printed as a number; exit 3, strict JSON, no traceback.
    import json

    from typer.testing import CliRunner

    from ilctrack.cli.app import app
    from ilctrack.paper.configs import paper_config

    data = paper_config(kind)
    data.update(plant=triple_integrator(0.8), nominal=triple_integrator(1.0), x0=None)
    data["controller"]["init"] = "zeros"
    del data["signals"]
    path = write_config(data)
    result = CliRunner().invoke(app, ["check-contraction", str(path), "--json"])
    assert result.exit_code == 3, result.output
    report = json.loads(result.stdout)
    assert report["norm_2"] is None and report["norm_2_status"] == "ill_conditioned"
    assert report["computable"] is False and report["guaranteed"] is False
    assert report["condition_nominal"] > 1e40
    # the spectral radius needs only C B_d: it is known, 1 - 0.8
    assert report["spectral_radius"] == pytest.approx(0.2, abs=1e-9)
    text = CliRunner().invoke(app, ["check-contraction", str(path)])
    assert text.exit_code == 3 and "Traceback" not in text.output
    assert "ill_conditioned" in text.output and "cannot be stated" in text.output


@pytest.mark.parametrize("scale", [1e-300, 1e100])
def test_extreme_input_gains_give_figures_or_statuses_never_a_crash(scale):
    import json

    plant = velocity_gain_plant(0.8)
    nominal = velocity_gain_plant(1.0)
    for model in (plant, nominal):
        model["B"] = (np.asarray(model["B"]) * scale).tolist()
    cfg = make_config("mpc", plant=plant, nominal=nominal)
    report = check_contraction(cfg)
    json.dumps(report.to_dict(), allow_nan=False)
    # the ratio G_a G_n^{-1} does not depend on the input scale
    if report.paper.norm_2 is not None:
        assert report.paper.norm_2 == pytest.approx(0.2, abs=1e-6)
