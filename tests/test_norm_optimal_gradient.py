"""Norm-optimal ILC against its closed form and its monotone bound; gradient ILC and its
largest stable step."""

import numpy as np
import pytest
from conftest import build, discretize, make_config, make_law, one_update, random_plant

from ilctrack.config.load import validate
from ilctrack.core.signals import lift
from ilctrack.criterion.contraction import check_contraction
from ilctrack.experiment.runner import run_experiment


def config(controller: dict, *overrides, **top):
    cfg = make_config("ilc_qp", *overrides, **top)
    data = cfg.model_dump(mode="json")
    data["controller"] = controller
    if "plant" in top or "nominal" in top:
        data.pop("signals", None)
    return validate(data, "test")


def test_norm_optimal_update_is_the_weighted_least_squares_solution():
    cfg = config({"kind": "ilc_norm_optimal", "Q": [2.0, 0.5], "R": [1e-3, 4e-3]})
    G = build(cfg)[0].G.matrix
    e = np.random.default_rng(0).normal(size=(100, 2))
    du = lift(one_update(make_law(cfg), np.zeros_like(e), e).plan)
    # closed form by another route: the stacked least-squares problem
    # min || [Q^1/2 G; R^1/2] du - [Q^1/2 e; 0] ||, solved by numpy's lstsq (SVD)
    q = np.tile([2.0, 0.5], 100) ** 0.5
    r = np.tile([1e-3, 4e-3], 100) ** 0.5
    A = np.vstack([q[:, None] * G, np.diag(r)])
    b = np.concatenate([q * lift(e), np.zeros(200)])
    expected = np.linalg.lstsq(A, b, rcond=None)[0]
    np.testing.assert_allclose(du, expected, rtol=1e-7, atol=1e-9 * np.abs(expected).max())


def test_norm_optimal_error_falls_monotonically_by_its_bound():
    # matched model (G_actual = G): ||e_{k+1}|| <= ||e_k|| / (1 + sigma_min^2), sigma_min of
    # Q^1/2 G R^-1/2 (Q = I here), every trial
    plant = make_config("ilc_qp").nominal.model_dump(exclude={"representation"})
    cfg = config(
        {"kind": "ilc_norm_optimal", "R": 1e-2, "max_iterations": 6, "tolerance": 1e-9},
        plant=plant,
        nominal=plant,
    )
    result = run_experiment(cfg)
    G = build(cfg)[0].G.matrix
    sigma_min = np.linalg.svd(G / np.sqrt(1e-2), compute_uv=False).min()
    bound = 1 / (1 + sigma_min**2)
    norms = [np.linalg.norm(result.reference - y) for y in result.outputs]
    for before, after in zip(norms, norms[1:], strict=False):
        assert after <= bound * before * (1 + 1e-9)
    # the law operator check-contraction reports is I - G (G^T G + R)^-1 G^T, norm < 1
    report = check_contraction(cfg).to_dict()["law_operator"]
    assert report["norm_2"] == pytest.approx(bound, rel=1e-6) and report["guaranteed"]


def test_under_mismatch_the_reported_law_operator_bounds_every_trial():
    cfg = config({"kind": "ilc_norm_optimal", "R": 1e-2, "max_iterations": 6, "tolerance": 1e-9})
    result = run_experiment(cfg)
    norm_2 = check_contraction(cfg).law_operator.norm_2
    G_a = discretize(cfg.plant, cfg.dt).lifted(cfg.steps)
    L = np.linalg.solve(
        build(cfg)[0].G.matrix.T @ build(cfg)[0].G.matrix + 1e-2 * np.eye(200),
        build(cfg)[0].G.matrix.T,
    )
    assert norm_2 == pytest.approx(np.linalg.norm(np.eye(200) - G_a @ L, 2), rel=1e-8)
    norms = [np.linalg.norm(result.reference - y) for y in result.outputs]
    for before, after in zip(norms, norms[1:], strict=False):
        assert after <= norm_2 * before * (1 + 1e-9)


def test_gradient_step_and_its_largest_stable_value():
    cfg = config({"kind": "ilc_gradient", "beta_fraction": 1.5})
    G = build(cfg)[0].G.matrix
    sigma = np.linalg.svd(G, compute_uv=False)[0]
    law = make_law(cfg)
    assert law.beta_max == pytest.approx(2 / sigma**2, rel=1e-9)
    e = np.random.default_rng(1).normal(size=(100, 2))
    update = one_update(law, np.zeros_like(e), e)
    np.testing.assert_allclose(lift(update.plan), 1.5 / sigma**2 * G.T @ lift(e), rtol=1e-9)
    assert update.diagnostics["beta_max"] == pytest.approx(2 / sigma**2, rel=1e-9)


def test_gradient_ilc_decreases_the_error_every_trial_below_the_bound():
    plant = make_config("ilc_qp").nominal.model_dump(exclude={"representation"})
    cfg = config(
        {"kind": "ilc_gradient", "beta_fraction": 1.9, "max_iterations": 20},
        plant=plant,
        nominal=plant,
    )
    result = run_experiment(cfg)
    norms = [np.linalg.norm(result.reference - y) for y in result.outputs]
    assert all(b < a for a, b in zip(norms, norms[1:], strict=False))
    assert check_contraction(cfg).law_operator.norm_2 <= 1 + 1e-12
    with pytest.raises(Exception, match="beta_fraction"):
        config({"kind": "ilc_gradient", "beta_fraction": 2.0})


def test_norm_optimal_by_the_riccati_sweep_equals_the_dense_gain():
    # above the dense size the gain is applied by a Riccati sweep over the trial
    from ilctrack.experiment.runner import run_experiment

    def cfg(representation):
        return make_config(
            "ilc_qp",
            f"nominal.representation={representation}",
            controller={
                "kind": "ilc_norm_optimal",
                "init": "zeros",
                "max_iterations": 4,
                "Q": 1.0,
                "R": 1e-3,
            },
        )

    dense, operator = run_experiment(cfg("lifted")), run_experiment(cfg("operator"))
    np.testing.assert_allclose(operator.error_history, dense.error_history, rtol=1e-9)
    np.testing.assert_allclose(operator.inputs, dense.inputs, rtol=1e-7, atol=1e-10)


def test_constrained_ilc_above_the_dense_size_takes_the_sparse_path():
    # N = 10,000: solver auto keeps the states as variables (tests/test_constrained_qp.py);
    # the dense solvers are refused there
    from ilctrack.config.load import ConfigError

    cfg = make_config("ilc_qp", "dt=0.001", controller={"kind": "ilc_constrained", "init": "zeros"})
    assert cfg.controller.solver == "auto"
    with pytest.raises(ConfigError, match="duration: ilc_constrained with solver daqp builds"):
        make_config(
            "ilc_qp",
            "dt=0.001",
            controller={"kind": "ilc_constrained", "init": "zeros", "solver": "daqp"},
        )


def test_the_riccati_sweep_equals_the_dense_gain_with_weights_per_channel():
    from ilctrack.controllers.ilc_norm_optimal import _dense_gain, _riccati_gain, lifted_weights

    rng = np.random.default_rng(5)
    for plant in (random_plant(rng, 5, 2, 2), random_plant(rng, 3, 1, 1)):
        cfg = make_config(
            "ilc_qp",
            "controller.init=zeros",
            plant=plant,
            nominal=plant,
            x0=None,
            reference={"kind": "samples", "values": np.zeros((100, len(plant["C"]))).tolist()},
        )
        problem, _ = build(cfg)
        p, m = problem.nominal.noutputs, problem.nominal.ninputs
        q = lifted_weights(list(rng.uniform(0.5, 2, p)), p, problem.N)
        r = lifted_weights(list(rng.uniform(1e-3, 1e-2, m)), m, problem.N)
        e = rng.normal(size=problem.N * p)
        u = rng.normal(size=problem.N * m)
        for s in (
            np.zeros(problem.N * m),
            lifted_weights(list(rng.uniform(0, 0.05, m)), m, problem.N),
        ):
            # with the input cost S (and without: the law as before)
            dense = _dense_gain(problem.G.matrix, q, r, s)(e, u)
            sweep = _riccati_gain(problem.nominal, problem.N, q, r, s)(e, u)
            np.testing.assert_allclose(sweep, dense, rtol=1e-9, atol=1e-9 * np.abs(dense).max())
