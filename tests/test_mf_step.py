"""Model-free ILC's steps (bb, bb_safeguarded, fixed) and its experiments under noise."""

from pathlib import Path

import numpy as np
import pytest
from conftest import build, discretize, make_config, make_law, one_update

from ilctrack.core.signals import lift
from ilctrack.experiment.build import build_experiment
from ilctrack.experiment.loop import one_update as update_once
from ilctrack.experiment.plant import SimulatedPlant
from ilctrack.experiment.runner import run_experiment


def two_norms(result):
    return np.array([np.linalg.norm(result.reference - y) for y in result.outputs])


def test_the_default_step_is_the_papers_plain_bb():
    cfg = make_config("ilc_mf")
    assert cfg.controller.step == "bb" and cfg.controller.free_response == "auto"


def test_safeguarded_bb_removes_the_spikes_and_beats_the_fixed_step():
    # The paper's setup. Plain BB: ||e||_2 rises to 2.06 x its first value and max|e| to
    # 2.72 x (5 trials above it); safeguarded: ||e||_2 never above, max|e| at most 1.113 x
    # (see the next test for why some rise is unavoidable); 394 plant trials on one machine,
    # 394 to 655 over BLAS threads and 1-ulp changes (docs/figures/reproducibility.md).
    plain = run_experiment(make_config("ilc_mf"))
    safe = run_experiment(
        make_config("ilc_mf", "controller.step=bb_safeguarded", "controller.max_iterations=300")
    )
    assert safe.status == "converged" and plain.status == "converged"
    assert two_norms(plain).max() > 2 * two_norms(plain)[0]
    assert two_norms(safe).max() <= two_norms(safe)[0] * (1 + 1e-9)
    assert max(safe.error_history) < 1.12 * safe.error_history[0] < max(plain.error_history)
    assert safe.plant_trials == 1 + 3 * safe.iterations  # trial, adjoint, direction
    # the best fixed step, 1.9 / ||G_actual||^2 (2 / ||G||^2 is the stability limit),
    # has not converged after 300 updates = 601 trials
    G_a = discretize(make_config("ilc_mf").plant, 0.1).lifted(100)
    alpha = 1.9 / np.linalg.norm(G_a, 2) ** 2
    fixed = run_experiment(
        make_config(
            "ilc_mf",
            "controller.step=fixed",
            f"controller.initial_step={alpha}",
            "controller.max_iterations=300",
        )
    )
    assert fixed.status == "max_iterations" and fixed.error_history[-1] > 10 * 0.01
    assert safe.plant_trials < fixed.plant_trials
    assert np.allclose(fixed.step_sizes, alpha)


def test_the_gradient_raises_max_abs_error_at_the_first_trial_for_every_step():
    # why the inf-norm cannot be kept below its first value by any step along G^T e_0
    cfg = make_config("ilc_mf")
    result = run_experiment(make_config("ilc_mf", "controller.max_iterations=0"))
    G_a = discretize(cfg.plant, cfg.dt).lifted(cfg.steps)
    e0 = lift(result.reference - result.outputs[0])
    g = G_a @ (G_a.T @ e0)
    first = np.abs(e0).max()
    assert all(np.abs(e0 - a * g).max() > first for a in np.logspace(-9, -1, 30))


@pytest.mark.parametrize("duration", ["100.0", "400.0"])
def test_the_safeguarded_first_step_is_scaled_to_the_plant(duration):
    # issue 13: plain BB's fixed first step 0.01 takes the error from 2 to 5e4 (N = 1000)
    # or 1.3e7 (N = 4000); the Cauchy step lowers ||e||_2 whatever the plant's size
    overrides = (f"duration={duration}", "controller.max_iterations=1", "controller.init=zeros")
    plain = run_experiment(make_config("ilc_mf", *overrides))
    safe = run_experiment(make_config("ilc_mf", *overrides, "controller.step=bb_safeguarded"))
    assert plain.error_history[1] > 1e3 * plain.error_history[0]
    norms = two_norms(safe)
    assert norms[1] < norms[0]
    # the first step is ||h||^2 / ||G h||^2, G h measured by the direction trial
    cauchy = safe.diagnostics["cauchy_step"][0]
    assert safe.step_sizes[0] == cauchy and 0 < cauchy < 1e-5


def exact_adjoint(cfg, e):
    G_a = discretize(cfg.plant, cfg.dt).lifted(cfg.steps)
    return G_a.T @ lift(e)


@pytest.mark.parametrize("mode", ["every_update", "differential"])
def test_free_response_modes_give_the_adjoint_under_a_repeating_disturbance(mode):
    cfg = make_config(
        "ilc_mf",
        f"controller.free_response={mode}",
        "controller.initial_step=1",
        "x0=[0.05, 0, -0.05, 0]",
        "disturbance={repeating: {at: output, kind: sinusoid, amplitude: 0.1, frequency_hz: 0.4}}",
    )
    experiment = build_experiment(cfg)
    plant = SimulatedPlant(experiment.plant_model, experiment.problem.x0, experiment.disturbance)
    rng = np.random.default_rng(2)
    u, e = rng.normal(size=(100, 2)), rng.normal(size=(100, 2))
    law = make_law(cfg)
    from ilctrack.core.protocol import Trial

    state = law.start()[1]
    trial = Trial(u=u, y=plant.run(u), e=e)
    requests = law.requests(state, trial, {})
    update = update_once(law, state, trial, plant.run)
    np.testing.assert_allclose(lift(update.plan - u), exact_adjoint(cfg, e), atol=1e-10)
    kinds = [r.kind for r in requests]
    assert kinds == (["zero_input"] if mode == "every_update" else []) + ["time_reversed_error"]


def test_repeats_average_the_noise_and_scale_keeps_the_adjoint():
    base = (
        "controller.initial_step=1",
        "controller.free_response=differential",
        "disturbance={measurement_noise: {sigma: 0.01}}",
    )
    rng = np.random.default_rng(3)
    u, e = rng.normal(size=(100, 2)), 0.01 * rng.normal(size=(100, 2))
    errors = {}
    for repeats in (1, 4):
        cfg = make_config(
            "ilc_mf", *base, f"controller.repeats={repeats}", "controller.experiment_scale=1.0"
        )
        exact = exact_adjoint(cfg, e)
        spread = []
        for seed in range(8):
            experiment = build_experiment(cfg)
            plant = SimulatedPlant(
                experiment.plant_model, experiment.problem.x0, experiment.disturbance, seed
            )
            from ilctrack.core.protocol import Trial

            law = make_law(cfg)
            state = law.start()[1]
            trial = Trial(u=u, y=plant.run(u), e=e)
            update = update_once(law, state, trial, plant.run)
            spread.append(np.linalg.norm(lift(update.plan - u) - exact))
        errors[repeats] = np.mean(spread)
    # the adjoint's noise: the y_k baseline's (not averaged) plus 1 / repeats of the
    # experiments'; with experiment_scale the input is 100x the error, the noise 1/100 x
    assert errors[4] < 0.85 * errors[1]
    noiseless = make_config(
        "ilc_mf", "controller.initial_step=1", "controller.experiment_scale=3.0"
    )
    problem, plant = build(noiseless)
    h = one_update(make_law(noiseless), np.zeros_like(e), e, plant).plan
    np.testing.assert_allclose(lift(h), exact_adjoint(noiseless, e), rtol=1e-9, atol=1e-14)


def test_direction_trial_curvature_is_the_lagged_cauchy_step():
    result = run_experiment(
        make_config(
            "ilc_mf",
            "controller.step=bb_safeguarded",
            "controller.curvature=direction_trial",
            "controller.max_iterations=30",
        )
    )
    steps, cauchy = result.step_sizes, result.diagnostics["cauchy_step"]
    assert steps[0] == cauchy[0]
    for k in range(1, len(steps)):
        # the lagged Cauchy step as it is when below alpha_c, else halved by the line
        # search but never below alpha_c
        lagged = cauchy[k - 1]
        tried = (
            [lagged]
            if lagged <= cauchy[k]
            else [max(lagged * 0.5**j, cauchy[k]) for j in range(60)]
        )
        assert any(np.isclose(steps[k], a, rtol=1e-12) for a in tried)
    norms = two_norms(result)
    assert norms.max() <= norms[0] * (1 + 1e-9)


def test_noise_options_lower_the_model_free_floor():
    # configs/ilc_mf_noisy.yaml (sigma = 1 mm, a constant input disturbance): differential
    # experiments, repeats, scale and direction_trial curvature against plain BB
    from ilctrack.config.load import apply_override, load_config, validate

    path = Path(__file__).resolve().parent.parent / "configs" / "ilc_mf_noisy.yaml"

    def floor(*overrides):
        data = load_config(path).model_dump(mode="json")
        for override in ("controller.max_iterations=60", *overrides):
            apply_override(data, override)
        result = run_experiment(validate(data, "test"))
        return np.mean(result.noise_free_error_history[-10:])

    plain = floor(
        "controller.step=bb",
        "controller.free_response=auto",
        "controller.repeats=1",
        "controller.experiment_scale=null",
    )
    assert floor() < 0.6 * plain  # 0.195 against 0.380 after 60 updates (measured)
