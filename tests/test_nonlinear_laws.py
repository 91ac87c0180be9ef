"""Model-based laws on the linearisation of a nonlinear nominal model (issue 18).

* On a linear ODE kept as an RK4 ``DiscreteOde`` (so every update goes through the
  linearisation: ``G_at``, the LTV operator, a gain or a QP per update), ``ilc_lqr`` and
  ``ilc_constrained`` give the same inputs, trial by trial, as the matrix form
  (``DiscreteStateSpace`` of the same discrete map), to 1e-9.
* On a pendulum that is not in the repository (nonlinear plant and model, mass and damping
  wrong) each converges: monotonically, as the local criterion (check-contraction, 0.2
  here) predicts for ILC-LQR, and inside its output bounds for ILC-constrained.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import ilctrack
from ilctrack.config.load import validate
from ilctrack.controllers import REGISTRY
from ilctrack.core.models import DiscreteStateSpace
from ilctrack.core.nonlinear import OdeModel
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.protocol import Trial

# -- a linear ODE through the linearisation path vs the matrix form ---------------------

# a damped two-mass chain, force on the first mass, position of the second measured: not
# a system of the repository; relative degree 2 in continuous time, 1 after the ZOH
CHAIN = OdeModel.from_expressions(
    states=["p1", "v1", "p2", "v2"],
    inputs=["f"],
    parameters={"k": 3.0, "c": 0.4, "m": 0.7},
    dynamics={
        "p1": "v1",
        "v1": "(f - k*(p1 - p2) - c*v1) / m",
        "p2": "v2",
        "v2": "(k*(p1 - p2) - c*v2) / m",
    },
    outputs={"y": "p1 + 0.5*p2"},
)


def chain_problems(N: int = 40, dt: float = 0.05, limits=None):
    """The chain as a nonlinear-path model (RK4 DiscreteOde, ``linearised``) and as the
    LTI model of the same discrete map (its constant Jacobians), with one reference."""
    assert CHAIN.is_linear
    ode = CHAIN.discretize(dt, substeps=8)
    ltv = ode.linearise(np.zeros((N, 1)), np.zeros(4))
    lti = DiscreteStateSpace(A=ltv.A[0], B=ltv.B[0], C=ltv.C[0], dt=dt)
    t = dt * np.arange(1, N + 1)
    reference = (0.3 * np.sin(np.pi * t / t[-1]) ** 2)[:, None]
    make = lambda model: TrackingProblem(  # noqa: E731
        nominal=model, reference=reference, x0=np.zeros(4), input_limits=limits
    )
    return make(ode), make(lti)


def iterate(law, plant, problem: TrackingProblem, updates: int) -> list[np.ndarray]:
    """The inputs of ``updates`` updates of ``law`` against ``plant`` (an LTI model)."""
    u, state = law.start()
    G_plant = plant.lifted(problem.N)
    inputs = [u]
    for _ in range(updates):
        y = (G_plant @ u.reshape(-1)).reshape(problem.N, -1)
        update = law.update(state, Trial(u=u, y=y, e=problem.reference - y), {})
        u, state = update.plan, update.state
        inputs.append(u)
    return inputs


def plant_of(problem: TrackingProblem, gain: float) -> DiscreteStateSpace:
    model = problem.nominal
    return dataclasses.replace(model, B=gain * model.B)


CASES = {
    "ilc_lqr": {"kind": "ilc_lqr", "init": "zeros", "Q": 10.0, "R": 0.1},
    "ilc_constrained": {
        "kind": "ilc_constrained",
        "init": "zeros",
        "R": 1e-4,
        "rate_limit": 0.6,
        "output_limits": [-0.05, 0.29],
    },
}


@pytest.mark.parametrize("kind", list(CASES))
def test_linear_ode_on_the_linearisation_path_is_the_matrix_form(kind):
    ode_problem, lti_problem = chain_problems(limits=(-4.0, 4.0))
    assert ode_problem.linearised and not lti_problem.linearised
    spec = REGISTRY[kind]
    params = spec.config.model_validate(CASES[kind])
    spec.check(params, ode_problem)
    plant = plant_of(lti_problem, 0.85)  # the plant's input gain 15 % below the model's
    a = iterate(spec.build(params, ode_problem), plant, ode_problem, 6)
    b = iterate(spec.build(params, lti_problem), plant, lti_problem, 6)
    scale = max(np.abs(u).max() for u in b)
    assert scale > 0.1
    for k, (ua, ub) in enumerate(zip(a, b, strict=True)):
        assert np.abs(ua - ub).max() < 1e-9 * scale, (k, np.abs(ua - ub).max())
    if kind == "ilc_constrained":  # the constraints were active: not an unconstrained copy
        rates = np.abs(np.diff(b[-1][:, 0]))
        assert rates.max() == pytest.approx(0.6, abs=1e-6)


# -- a nonlinear pendulum ----------------------------------------------------------------

PLANT = {"m": 0.6, "l": 0.7, "b": 0.05, "g": 9.81}
NOMINAL = {"m": 0.66, "l": 0.7, "b": 0.04, "g": 9.81}
SWING = "(tau - b*omega - m*g*l*sin(theta)) / (m*l**2)"


def pendulum(parameters: dict) -> dict:
    return {
        "kind": "ode",
        "states": ["theta", "omega"],
        "inputs": ["tau"],
        "parameters": parameters,
        "dynamics": {"theta": "omega", "omega": SWING},
        "outputs": {"angle": "theta"},
    }


def pendulum_config(controller: dict, plant=PLANT, nominal=NOMINAL, top: float = 0.6) -> dict:
    """The pendulum of PLANT learning on a nonlinear model of it, swinging out to ``top``
    rad and back in 2 s (N = 80)."""
    return {
        "name": "pendulum_laws",
        "dt": 0.025,
        "duration": 2.0,
        "plant": pendulum(plant),
        "nominal": pendulum(nominal),
        "reference": {
            "kind": "waypoints",
            "points": [[0.0], [top], [top], [0.0]],
            "times": [0.0, 0.7, 1.3, 2.0],
        },
        "input_limits": [-15.0, 15.0],
        "controller": {"init": "zeros", "max_iterations": 25, "tolerance": 1e-6, **controller},
    }


def test_ilc_lqr_on_the_pendulum_converges_as_the_local_criterion_says():
    """With R small the LQR gain is close to G_k^{-1}, so each update contracts the error
    by about the local criterion ||I - G_a G_n^-1||_2 (the plant's and the model's input
    gains 1 / (m l^2) differ by 10 %: 0.1 at rest) and it falls every trial."""
    cfg = validate(pendulum_config({"kind": "ilc_lqr", "Q": 1.0, "R": 1e-9, "norm": "2"}), "p")
    result = ilctrack.run(cfg)
    errors = result.error_history
    assert result.converged, (result.status, errors)
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False)), errors
    local = ilctrack.check_contraction(cfg).paper.norm_2
    assert 0.05 < local < 0.3
    ratios = np.array(errors[1:]) / np.array(errors[:-1])
    assert ratios[0] < 2 * local  # the first update contracts about as predicted
    assert np.median(ratios) < 1.5 * local


def test_ilc_lqr_recomputes_its_gain_along_the_trial():
    """The gain of update k is dlqr(I, -G_k, Q, R) of the linearisation along u_k: after a
    run, the law's K equals the gain recomputed from scratch at the last input it saw."""
    from ilctrack.controllers import ilc_lqr
    from ilctrack.experiment.build import build_experiment

    cfg = validate(pendulum_config({"kind": "ilc_lqr", "max_iterations": 2}), "p")
    experiment = build_experiment(cfg)
    law = REGISTRY["ilc_lqr"].build(cfg.controller, experiment.problem)
    K0 = law.K.copy()
    u = 2.0 * np.sin(np.linspace(0, np.pi, experiment.problem.N))[:, None]
    y = experiment.problem.nominal.simulate(u, experiment.problem.x0)[1]
    law.update({}, Trial(u=u, y=y, e=experiment.problem.reference - y), {})
    fresh = ilc_lqr.lqr_gain_svd(experiment.problem.G_at(u).matrix, 10.0, 0.1)
    assert np.abs(law.K - fresh).max() < 1e-12 * np.abs(fresh).max()
    assert np.abs(law.K - K0).max() > 1e-3 * np.abs(K0).max()  # it did change


@pytest.mark.parametrize("solver", ["daqp", "clarabel"])
def test_ilc_constrained_on_the_pendulum_converges_inside_its_bounds(solver):
    """Output bounds 0.61 above and the rate limit: the learned swing stays inside them
    (the prediction the bounds hold is first-order; the measured output of the converged
    trials is inside to 1e-4) and the error falls to the floor the limits allow."""
    controller = {
        "kind": "ilc_constrained",
        "R": 1e-6,
        "output_limits": [-0.02, 0.61],
        "solver": solver,
        "max_iterations": 12,
    }
    cfg = validate(pendulum_config(controller), "p")
    result = ilctrack.run(cfg)
    errors = result.error_history
    assert result.status.value in ("converged", "max_iterations"), (result.status, result.message)
    assert errors[-1] < 2e-4, errors
    assert all(b < a * 1.001 for a, b in zip(errors, errors[1:], strict=False)), errors
    for y in result.outputs[3:]:
        assert y.max() <= 0.61 + 1e-4 and y.min() >= -0.02 - 1e-4
    assert np.abs(result.inputs).max() <= 15.0


def test_ilc_constrained_output_bound_is_held_where_the_reference_breaks_it():
    """A bound below the top of the swing: tracking cannot reach it, and the learned output
    sits at the bound (to first order: within 1e-3) rather than at the reference."""
    controller = {"kind": "ilc_constrained", "R": 1e-6, "output_limits": [-1.0, 0.5]}
    cfg = validate(pendulum_config({**controller, "max_iterations": 10}), "p")
    result = ilctrack.run(cfg)
    last = result.outputs[-1][:, 0]
    assert last.max() == pytest.approx(0.5, abs=1e-3)
    assert result.error_history[-1] == pytest.approx(0.1, abs=2e-3)  # 0.6 - 0.5 at the top


def test_ilc_constrained_sparse_is_refused_on_a_nonlinear_model():
    data = pendulum_config({"kind": "ilc_constrained", "solver": "sparse"})
    with pytest.raises(ValueError, match="controller.solver: ilc_constrained with solver sparse"):
        validate(data, "p")


# -- the per-update local criterion (metrics.json local_contraction) ----------------------


def chain_config(controller: dict) -> dict:
    """The linear chain as ``kind: ode`` (the plant's force 20 % weaker than the model's)."""
    chain = {
        "kind": "ode",
        "states": ["p1", "v1", "p2", "v2"],
        "inputs": ["f"],
        "dynamics": {
            "p1": "v1",
            "v1": "(a*f - k*(p1 - p2) - c*v1) / m",
            "p2": "v2",
            "v2": "(k*(p1 - p2) - c*v2) / m",
        },
        "outputs": {"y": "p1 + 0.5*p2"},
    }
    values = {"k": 3.0, "c": 0.4, "m": 0.7}
    return {
        "name": "chain",
        "dt": 0.05,
        "duration": 2.0,
        "plant": {**chain, "parameters": {**values, "a": 0.8}},
        "nominal": {**chain, "parameters": {**values, "a": 1.0}},
        "reference": {
            "kind": "waypoints",
            "points": [[0.0], [0.3], [0.3], [0.0]],
            "times": [0.0, 0.7, 1.3, 2.0],
        },
        "controller": {"init": "zeros", "max_iterations": 5, "tolerance": 1e-9, **controller},
    }


@pytest.mark.parametrize("kind", ["ilc_qp", "ilc_norm_optimal", "ilc_lqr"])
def test_per_update_criterion_of_a_linear_ode_is_check_contractions_figure(kind):
    from ilctrack.results.metrics import metrics

    cfg = validate(chain_config({"kind": kind}), "chain")
    figure = ilctrack.check_contraction(cfg).paper.norm_2
    assert figure == pytest.approx(0.2, abs=1e-9)  # G_actual = 0.8 G_nominal exactly
    result = ilctrack.run(cfg)
    record = metrics(result)["local_contraction"]
    assert len(record["norm_2"]) == len(result.error_history) - 1 == 5
    assert np.abs(np.array(record["norm_2"]) - figure).max() < 1e-9
    assert "linearised along each update's trial input" in record["basis"]


def test_per_update_criterion_on_the_pendulum_is_finite_and_follows_the_trials():
    from ilctrack.criterion.contraction import local_contraction
    from ilctrack.results.metrics import metrics

    cfg = validate(pendulum_config({"kind": "ilc_qp", "max_iterations": 6}), "p")
    result = ilctrack.run(cfg)
    values = metrics(result)["local_contraction"]["norm_2"]
    assert len(values) == len(result.error_history) - 1
    assert all(v is not None and np.isfinite(v) for v in values)
    assert max(values) - min(values) > 1e-3  # the linearisations move with the swing
    # update 0 is along trial 0's input: check-contraction's local figure
    assert values[0] == pytest.approx(ilctrack.check_contraction(cfg).paper.norm_2, abs=1e-9)
    # update k's figure, independently: eq. 47 on the dense linearisations along u_k
    from ilctrack.experiment.build import build_experiment

    experiment = build_experiment(cfg)
    u = result.inputs[3]
    Ga = experiment.plant_model.linearise(u, experiment.plant_x0).lifted()
    Gn = experiment.problem.nominal.linearise(u, experiment.problem.x0).lifted()
    M = np.eye(Ga.shape[0]) - Ga @ np.linalg.inv(Gn)
    assert values[3] == pytest.approx(np.linalg.norm(np.tril(M), 2), rel=1e-9)
    # no plant model (learning on a machine): not computed, and it says why
    data = pendulum_config({"kind": "ilc_qp"})
    del data["plant"]
    found = local_contraction(validate(data, "p"), result.inputs)
    assert found.norm_2 == [None] * (len(result.inputs) - 1)
    assert "no plant model" in found.basis


def test_check_contraction_mentions_the_per_update_record(tmp_path):
    import yaml
    from typer.testing import CliRunner

    from ilctrack.cli.app import app

    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(pendulum_config({"kind": "ilc_qp"})))
    out = CliRunner().invoke(app, ["check-contraction", str(path)])
    assert out.exit_code == 0, out.output
    assert "metrics.json as local_contraction.norm_2" in " ".join(out.output.split())


def test_per_update_norm_above_the_exact_svd_size_is_the_full_svds():
    """Above EXACT_SVD_ROWS the 2-norm comes from ARPACK (the largest singular value
    alone): on a random causal pair of 2 x 2 blocks it equals the full SVD's to 1e-10, and
    it is the same number on every call (a fixed start)."""
    from ilctrack.criterion.contraction import EXACT_SVD_ROWS, _local_norm_2

    rng = np.random.default_rng(4)
    N, m = EXACT_SVD_ROWS // 2 + 50, 2

    def causal() -> np.ndarray:
        blocks = np.tril(np.ones((N, N)))[:, None, :, None] * rng.normal(0, 0.02, (N, m, N, m))
        G = blocks.reshape(N * m, N * m)
        return G + 2 * np.eye(N * m)

    Ga, Gn = causal(), causal()
    M = np.eye(N * m) - Ga @ np.linalg.inv(Gn)
    blocks = M.reshape(N, m, N, m).copy()
    blocks.transpose(0, 2, 1, 3)[np.triu_indices(N, 1)] = 0.0
    exact = np.linalg.norm(blocks.reshape(N * m, N * m), 2)
    found = _local_norm_2(Ga, Gn, N, m)
    assert N * m > EXACT_SVD_ROWS
    assert found == pytest.approx(exact, rel=1e-10)
    assert _local_norm_2(Ga, Gn, N, m) == found
