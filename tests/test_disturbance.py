"""Noise and disturbances on the actual plant (ilctrack.experiment.plant): what each adds, seeded
and reproducible, recorded in the metrics; the laws never see them."""

import numpy as np
import pytest
from conftest import CONFIGS, build, discretize, make_config, shipped

from ilctrack.config.load import ConfigError
from ilctrack.experiment.build import build_experiment
from ilctrack.experiment.plant import SimulatedPlant
from ilctrack.experiment.runner import run_experiment
from ilctrack.results.metrics import Metrics


def source(cfg):
    experiment = build_experiment(cfg)
    return SimulatedPlant(
        experiment.plant_model, experiment.problem.x0, experiment.disturbance, seed=cfg.seed
    )


def test_the_same_seed_gives_identical_numbers_and_another_seed_others():
    a = run_experiment(shipped("disturbed", "controller.max_iterations=4"))
    b = run_experiment(shipped("disturbed", "controller.max_iterations=4"))
    c = run_experiment(shipped("disturbed", "controller.max_iterations=4", "seed=8"))
    np.testing.assert_array_equal(a.outputs, b.outputs)
    assert a.error_history == b.error_history
    assert np.abs(a.outputs - c.outputs).max() > 1e-4
    assert Metrics.of(a).seed == 7 and Metrics.of(c).seed == 8


def test_measurement_noise_is_gaussian_with_the_given_sigma_per_output():
    cfg = make_config("ilc_qp", "disturbance={measurement_noise: {sigma: [0.01, 0.03]}}")
    plant = source(cfg)
    u = np.random.default_rng(0).normal(size=(cfg.steps, 2))
    clean = discretize(cfg.plant, cfg.dt).simulate(u, np.zeros(4))[1]
    noise = np.concatenate([plant.run(u) - clean for _ in range(40)])
    np.testing.assert_allclose(plant.last_noise_free, clean, atol=1e-12)
    np.testing.assert_allclose(noise.std(axis=0), [0.01, 0.03], rtol=0.05)
    assert np.abs(noise.mean(axis=0)).max() < 0.003


def test_repeating_disturbances_add_where_they_enter():
    cfg = make_config(
        "ilc_qp",
        "disturbance={repeating: {at: input, kind: sinusoid, amplitude: [0.5, 0.2], "
        "frequency_hz: 0.3, phase: 0.1}}",
    )
    model = discretize(cfg.plant, cfg.dt)
    t_u = cfg.dt * np.arange(cfg.steps)
    d = np.sin(2 * np.pi * 0.3 * t_u + 0.1)[:, None] * [0.5, 0.2]
    u = np.ones((cfg.steps, 2))
    plant = source(cfg)
    np.testing.assert_allclose(plant.run(u), model.simulate(u + d, np.zeros(4))[1], atol=1e-12)
    np.testing.assert_allclose(plant.run(u), plant.run(u))  # the same every trial
    out = make_config("ilc_qp", "disturbance={repeating: {at: output, kind: constant, value: 0.1}}")
    y = source(out).run(u)
    np.testing.assert_allclose(y, model.simulate(u, np.zeros(4))[1] + 0.1, atol=1e-12)


def test_a_disturbance_from_a_csv_file(tmp_path):
    cfg = shipped("disturbed_samples")
    d = np.loadtxt(CONFIGS / "disturbance_samples.csv", delimiter=",")
    model = discretize(cfg.plant, cfg.dt)
    u = np.zeros((cfg.steps, 2))
    np.testing.assert_allclose(source(cfg).run(u), model.simulate(d, np.zeros(4))[1], atol=1e-12)
    bad = tmp_path / "short.csv"
    np.savetxt(bad, np.zeros((10, 2)), delimiter=",")
    with pytest.raises(ConfigError, match="disturbance.repeating.file: must hold N x inputs"):
        make_config(
            "ilc_qp", f"disturbance={{repeating: {{at: input, kind: samples, file: {bad}}}}}"
        )
    with pytest.raises(ConfigError, match="disturbance.repeating.file: cannot read"):
        make_config("ilc_qp", "disturbance={repeating: {kind: samples, file: /nonexistent.csv}}")


def test_trial_varying_and_initial_state_variation_are_fresh_each_trial():
    cfg = make_config(
        "ilc_qp",
        "disturbance={trial_varying: {at: output, sigma: 0.02}, "
        "initial_state: {sigma: [0.1, 0.0, 0.1, 0.0]}}",
    )
    plant = source(cfg)
    u = np.zeros((cfg.steps, 2))
    y1, y2 = plant.run(u), plant.run(u)
    assert np.abs(y1 - y2).max() > 0.01
    # position offsets only (velocity sigma 0): each trial's free response is a constant
    # offset plus the white output disturbance
    assert np.std(y1 - y1.mean(axis=0)) == pytest.approx(0.02, rel=0.15)


def test_the_sigmas_must_fit_the_channels():
    with pytest.raises(ConfigError, match=r"disturbance.measurement_noise.sigma: must be one"):
        make_config("ilc_qp", "disturbance={measurement_noise: {sigma: [0.1, 0.1, 0.1]}}")
    with pytest.raises(ConfigError, match="disturbance.initial_state.sigma: a standard deviation"):
        make_config("ilc_qp", "disturbance={initial_state: {sigma: -1.0}}")


def test_noisy_runs_record_the_noise_free_error_and_stop_at_max_iterations():
    result = run_experiment(shipped("noisy", "controller.max_iterations=8"))
    m = Metrics.of(result)
    assert result.status == "max_iterations" and "measurement noise" in result.message
    assert len(m.noise_free_error_history) == len(m.error_history) == 9
    # the true error lies below the measured one, which carries the noise
    assert m.noise_free_error_floor.mean < m.error_floor.mean
    assert m.error_floor.trials == 9 and m.error_floor.std > 0
    quiet = Metrics.of(run_experiment(make_config("ilc_qp")))
    assert quiet.noise_free_error_history is None and quiet.noise_free_error_floor is None
    assert quiet.error_floor.trials == 4 and quiet.limit_violation == 0


def test_a_learning_gain_lowers_the_noise_free_floor():
    plain = Metrics.of(run_experiment(shipped("noisy", "controller.max_iterations=20")))
    gain = Metrics.of(run_experiment(shipped("noisy_gain", "controller.max_iterations=20")))
    assert gain.noise_free_error_floor.mean < 0.8 * plain.noise_free_error_floor.mean


def test_a_repeating_disturbance_is_learned_away_by_ilc():
    cfg = make_config(
        "ilc_qp", "disturbance={repeating: {at: output, kind: constant, value: [0.05, -0.02]}}"
    )
    result = run_experiment(cfg)
    assert result.status == "converged"
    problem, _ = build(cfg)  # the law's problem knows nothing of it
    assert not hasattr(problem, "disturbance")
