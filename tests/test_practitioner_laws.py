"""The laws practitioners design first: PD-type ILC with a lead, a general FIR learning
filter (ilc_fir), the frequency-domain criterion, and norm-optimal ILC with an input cost
S. Each is checked against an independent computation written here."""

import json

import numpy as np
import pytest
import scipy.signal
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.config.load import validate
from ilctrack.controllers import REGISTRY
from ilctrack.core.filters import QFilter
from ilctrack.criterion.contraction import check_contraction
from ilctrack.criterion.frequency import frequency_criterion
from ilctrack.experiment.runner import run_experiment
from tests.conftest import build, discretize, make_law, one_update
from tests.test_verdict import LOOP, config_data, lag, oscillator

# a plant not in the repository: a lag in series with an oscillator (3 states), SISO
SERIES = {
    "A": [[-3.0, 0.0, 0.0], [0.0, 0.0, 1.0], [2.0, -16.0, -3.2]],
    "B": [[3.0], [0.0], [0.0]],
    "C": [[0.0, 8.0, 0.0]],
}


def cfg_for(controller: dict, setup=None, **top):
    setup = setup or dict(plant=lag(4.0, 4.8), nominal=lag(5.0, 5.0), x0=[0])
    return validate({**config_data({**LOOP, **controller}, setup), **top}, "test")


def reference_pd(e: np.ndarray, kp: np.ndarray, kd: np.ndarray, lead: int) -> np.ndarray:
    """du[t] = kp e[t+lead] + kd (e[t+lead] - e[t+lead-1]), e = 0 outside, by a plain loop."""
    N = e.shape[0]

    def at(s):
        return e[s] if 0 <= s < N else np.zeros(e.shape[1])

    return np.array([kp @ at(t + lead) + kd @ (at(t + lead) - at(t + lead - 1)) for t in range(N)])


@pytest.mark.parametrize("lead", [0, 1, 3])
def test_pd_lead_update_and_lifted_matrix_match_the_law_as_written(lead):
    rng = np.random.default_rng(lead)
    cfg = cfg_for({"kind": "ilc_pd", "kp": 0.7, "kd": 0.3, "lead": lead})
    law = make_law(cfg)
    u, e = rng.normal(size=(40, 1)), rng.normal(size=(40, 1))
    du = one_update(law, u, e).plan - u
    np.testing.assert_allclose(du, reference_pd(e, np.eye(1) * 0.7, np.eye(1) * 0.3, lead))
    problem, _ = build(cfg)
    L = REGISTRY["ilc_pd"].operator.learning_matrix(cfg.controller, problem)
    np.testing.assert_allclose(L @ e.ravel(), du.ravel(), atol=1e-14)


@pytest.mark.parametrize("lead", [0, 2])
def test_fir_with_pd_taps_is_the_pd_law(lead):
    """ilc_fir with taps [kp + kd, -kd] runs exactly ilc_pd's iteration."""
    pd = cfg_for({"kind": "ilc_pd", "kp": 0.5, "kd": 1.5, "lead": lead, "max_iterations": 6})
    fir = cfg_for({"kind": "ilc_fir", "taps": [2.0, -1.5], "lead": lead, "max_iterations": 6})
    a, b = run_experiment(pd), run_experiment(fir)
    np.testing.assert_allclose(a.error_history, b.error_history, rtol=1e-12)
    np.testing.assert_allclose(a.inputs, b.inputs, rtol=1e-12, atol=1e-15)


def test_fir_lifted_matrix_is_its_update_for_matrix_taps():
    rng = np.random.default_rng(3)
    taps = [rng.normal(size=(2, 2)).round(3).tolist() for _ in range(4)]
    data = config_data({**LOOP, "kind": "ilc_fir", "taps": taps, "lead": 2})
    from ilctrack.paper.configs import paper_config

    paper = paper_config("ilc_qp")
    data.update(
        plant=paper["plant"],
        nominal=paper["nominal"],
        x0=paper["x0"],
        reference={"kind": "samples", "values": rng.normal(size=(40, 2)).round(3).tolist()},
    )
    cfg = validate(data, "test")
    law = make_law(cfg)
    u, e = rng.normal(size=(40, 2)), rng.normal(size=(40, 2))
    du = one_update(law, u, e).plan - u
    expected = np.zeros_like(e)  # du[t] = sum_j taps[j] e[t + 2 - j], here by a loop
    for t in range(40):
        for j, tap in enumerate(taps):
            if 0 <= t + 2 - j < 40:
                expected[t] += np.asarray(tap) @ e[t + 2 - j]
    np.testing.assert_allclose(du, expected, atol=1e-13)
    problem, _ = build(cfg)
    L = REGISTRY["ilc_fir"].operator.learning_matrix(cfg.controller, problem)
    np.testing.assert_allclose(L @ e.ravel(), du.ravel(), atol=1e-13)


def fft_criterion(model, taps, lead, M=4096, q_gain=None):
    """The frequency criterion by FFT: P from M Markov parameters, e^{jw lead} L from the
    taps placed at sample (j - lead) mod M, on the FFT grid w_k = 2 pi k / M."""
    h = model.markov_parameters(M)[:, 0, 0]
    P = np.fft.fft(h)
    placed = np.zeros(M)
    for j, tap in enumerate(taps):
        placed[(j - lead) % M] += tap
    Lam = np.fft.fft(placed)
    k = np.arange(1, M // 2)
    symbol = 1 - Lam[k] * P[k]
    if q_gain is not None:
        symbol = q_gain[k] * (1 - Lam[k] * P[k])
    return 2 * np.pi * k / M, np.abs(symbol)


@pytest.mark.parametrize("lead", [0, 1, 4])
def test_frequency_criterion_equals_an_independent_fft_computation(lead):
    model = discretize(validate_plant(SERIES), 0.05)
    taps = np.array([0.8, -0.3, 0.1])
    omega, expected = fft_criterion(model, taps, lead)
    got = frequency_criterion(
        model.A, model.B, model.C, 0.05, taps[:, None, None], lead, omega=omega
    )
    np.testing.assert_allclose(got.magnitude, expected, rtol=1e-9, atol=1e-12)
    assert got.exact_bound == (lead == 0)


def test_frequency_criterion_with_a_q_filter_against_fft():
    model = discretize(validate_plant(SERIES), 0.05)
    Q = QFilter(cutoff_hz=2.0, order=2, dt=0.05)
    M = 4096
    impulse = np.zeros(M)
    impulse[0] = 1.0
    # the forward-backward filter's gain is |H|^2, H the causal filter's response
    H = np.fft.fft(scipy.signal.sosfilt(Q.sos, impulse))
    taps = np.array([0.8, -0.3])
    omega, expected = fft_criterion(model, taps, 1, M=M, q_gain=np.abs(H) ** 2)
    got = frequency_criterion(
        model.A, model.B, model.C, 0.05, taps[:, None, None], 1, q_gain=Q.gain, omega=omega
    )
    np.testing.assert_allclose(got.magnitude, expected, rtol=1e-7, atol=1e-10)


def validate_plant(model: dict):
    cfg = cfg_for({"kind": "ilc_pd", "kp": 0.1}, dict(plant=model, nominal=model, x0=[0, 0, 0]))
    return cfg.plant


@pytest.mark.parametrize("gains", [(2.0, 0.0), (0.5, 1.0), (6.0, 0.0)])
def test_causal_frequency_criterion_bounds_the_trials_2_norm(gains):
    """lead 0, no Q-filter: the lifted M is a section of the symbol's Toeplitz operator, so
    ||M||_2 <= max_w |1 - L P| (module docstring of criterion.frequency)."""
    kp, kd = gains
    report = check_contraction(cfg_for({"kind": "ilc_pd", "kp": kp, "kd": kd}))
    assert report.frequency.exact_bound
    assert report.law_operator.norm_2 <= report.frequency.peak * (1 + 1e-9)


@pytest.mark.slow
def test_fir_in_check_contraction_run_compare_and_sweep(write_config, tmp_path):
    """ilc_fir works through every command: check-contraction (with --plot), run, compare,
    sweep."""
    data = config_data({**LOOP, "kind": "ilc_fir", "taps": [1.5, -0.5], "max_iterations": 4})
    data.update(plant=lag(4.0, 4.8), nominal=lag(5.0, 5.0), x0=[0])
    path = write_config(data, "fir.yaml")
    runner = CliRunner()
    plot = tmp_path / "frequency.png"
    result = runner.invoke(app, ["check-contraction", str(path), "--json", "--plot", str(plot)])
    assert result.exit_code in (0, 1), result.output
    report = json.loads(result.stdout)
    assert report["law"] == "ilc_fir" and "frequency" in report and plot.stat().st_size > 0
    assert report["frequency"]["peak"] > 0
    out = tmp_path / "results"
    assert runner.invoke(app, ["run", str(path), "-q", "--results-dir", str(out)]).exit_code == 0
    compared = runner.invoke(
        app, ["compare", str(path), str(path), "-q", "--results-dir", str(out)]
    )
    assert compared.exit_code == 0, compared.output
    sweep = write_config(
        {"base": str(path), "axes": {"controller.taps.0": [1.0, 1.5]}}, "sweep.yaml"
    )
    swept = runner.invoke(app, ["sweep", str(sweep), "-q", "--results-dir", str(out)])
    assert swept.exit_code == 0, swept.output


def norm_optimal(S, setup=None, **controller):
    setup = setup or dict(plant=oscillator(1.2, 0.39), nominal=oscillator(1.0, 0.3), x0=[0, 0])
    return cfg_for({"kind": "ilc_norm_optimal", "Q": 1.0, "R": 1e-3, "S": S, **controller}, setup)


@pytest.mark.parametrize("representation", ["lifted", "operator"])
def test_norm_optimal_with_input_cost_is_its_closed_form(representation):
    """du = (G^T Q G + R + S)^{-1} (G^T Q e - S u), dense and by the Riccati sweep."""
    rng = np.random.default_rng(5)
    data = config_data({**LOOP, "kind": "ilc_norm_optimal", "Q": 2.0, "R": 1e-3, "S": 0.05})
    data.update(plant=oscillator(1.2, 0.39), nominal=oscillator(1.0, 0.3), x0=[0, 0])
    data["nominal"] = {**data["nominal"], "representation": representation}
    cfg = validate(data, "test")
    law = make_law(cfg)
    u, e = rng.normal(size=(40, 1)), rng.normal(size=(40, 1))
    du = (one_update(law, u, e).plan - u).ravel()
    G = discretize(cfg.nominal, cfg.dt).lifted(40)
    H = 2.0 * G.T @ G + (1e-3 + 0.05) * np.eye(40)
    expected = np.linalg.solve(H, 2.0 * G.T @ e.ravel() - 0.05 * u.ravel())
    np.testing.assert_allclose(du, expected, rtol=1e-8, atol=1e-10)


def test_norm_optimal_with_input_cost_converges_to_the_regularised_optimum():
    """On the nominal model the iteration's fixed point is u* = (G^T Q G + S)^{-1} G^T Q r,
    the minimiser of ||r - G u||_Q^2 + ||u||_S^2; check-contraction judges the input
    iteration and the change of the input falls as it says."""
    model = oscillator(1.0, 0.3)
    cfg = norm_optimal(0.05, dict(plant=model, nominal=model, x0=[0, 0]), max_iterations=60)
    report = check_contraction(cfg)
    assert report.signal == "input" and report.operator == "I - (L G_actual + F)"
    assert report.guaranteed
    result = run_experiment(cfg)
    G = discretize(cfg.nominal, cfg.dt).lifted(40)
    r = result.reference.ravel()
    optimum = np.linalg.solve(G.T @ G + 0.05 * np.eye(40), G.T @ r)
    np.testing.assert_allclose(result.inputs[-1].ravel(), optimum, rtol=1e-6, atol=1e-8)
    u = result.inputs.reshape(len(result.error_history), -1)
    step = np.linalg.norm(np.diff(u, axis=0), axis=1)
    assert np.all(step[1:] <= report.law_operator.norm_2 * step[:-1] * (1 + 1e-7) + 1e-14)


def test_norm_optimal_without_input_cost_is_unchanged():
    a = run_experiment(norm_optimal(0.0))
    b = run_experiment(
        cfg_for(
            {"kind": "ilc_norm_optimal", "Q": 1.0, "R": 1e-3},
            dict(plant=oscillator(1.2, 0.39), nominal=oscillator(1.0, 0.3), x0=[0, 0]),
        )
    )
    assert a.error_history == b.error_history
    assert check_contraction(norm_optimal(0.0)).signal == "error"


@pytest.mark.slow
def test_the_documented_oscillator_design():
    """docs/laws.md, "Will the configured law converge?": the oscillator example, number by
    number (the page states them; the runs below derive them)."""
    from tests.conftest import page_with

    text = " ".join(page_with("## Will the configured law converge?").split())
    for stated in (
        "`kp: 0.8` has frequency peak 1.62 and 2-norm 1.60",
        "its error falls to 0.017 and rises again",
        "has frequency peak 0.39 and input-operator 2-norm 0.87 (exit 0)",
        "falls from 1.0 to a floor of 0.0024 in 100 updates (ILC-QP, with the model: 0.00031 in 5)",
    ):
        assert stated in text, stated
    t = 0.01 * np.arange(1, 501)
    reference = 0.5 * (1 - np.cos(2 * np.pi * t / 5))

    def run(controller):
        data = config_data({**LOOP, **controller}, MISMATCH_OSCILLATOR)
        data.update(
            dt=0.01,
            duration=5.0,
            reference={"kind": "samples", "values": [[float(v)] for v in reference.round(6)]},
        )
        data["controller"].update(max_iterations=100, tolerance=1e-3, norm="inf")
        for default in ("growth_window", "divergence_factor"):  # the stopping rule as shipped
            del data["controller"][default]
        cfg = validate(data, "readme")
        return check_contraction(cfg), run_experiment(cfg)

    report, result = run({"kind": "ilc_pd", "kp": 0.8})
    assert round(report.frequency.peak, 2) == 1.62 and round(report.law_operator.norm_2, 2) == 1.60
    assert result.status == "diverged" and round(min(result.error_history), 3) == 0.017
    report, result = run({"kind": "ilc_pd", "kp": 0.8, "lead": 22, "q_filter": {"cutoff_hz": 2.0}})
    assert round(report.frequency.peak, 2) == 0.39 and round(report.law_operator.norm_2, 2) == 0.87
    assert report.exit_code == 0 and report.signal == "input"
    assert result.error_history[0] == pytest.approx(1.0, abs=1e-6)
    assert round(result.error_history[-1], 4) == 0.0024 and len(result.error_history) == 101
    report, result = run({"kind": "ilc_qp"})
    assert result.iterations == 5 and round(result.error_history[-1], 5) == 0.00031


MISMATCH_OSCILLATOR = dict(plant=oscillator(1.2, 0.39), nominal=oscillator(1.0, 0.3), x0=[0, 0])
