"""``ilc_nlp``, the two-step nonlinear law (estimation NLP, then control NLP; Volckaert,
Diehl and Swevers 2013).

* Step (a) against its closed form: ``alpha = (I (1 + w_alpha) + w_smooth D^T D)^{-1}
  (y - y_n(u))``, a linear least-squares problem in alpha (u is fixed).
* On a linear plant/model pair not in the repository (a two-mass chain whose force is 20 %
  weaker than the model's) ilc_nlp without weights makes ILC-QP's updates (the docstring's
  relation), and with ``w_du > 0`` reaches the same fixed point by another path.
* On a nonlinear pendulum not in the repository it converges as the LTV path does (the
  same trial count as ILC-QP's Newton inversion; norm-optimal ILC beside it).
* Input and output limits hold; check-contraction says not applicable, and why; it learns
  inside mpc_ilc on a linear nominal model, and what it cannot do there is one line.
"""

from __future__ import annotations

import numpy as np
import pytest

import ilctrack
from ilctrack.config.load import validate
from ilctrack.controllers import REGISTRY
from ilctrack.experiment.build import build_experiment
from tests.test_nonlinear_laws import chain_config, pendulum_config


def built(data: dict):
    cfg = validate(data, "nlp")
    experiment = build_experiment(cfg)
    return cfg, experiment, REGISTRY["ilc_nlp"].build(cfg.controller, experiment.problem)


@pytest.mark.parametrize("w_alpha, w_smooth", [(0.0, 0.0), (0.5, 0.0), (0.2, 3.0)])
def test_estimation_nlp_is_its_closed_form(w_alpha, w_smooth):
    _, experiment, law = built(
        pendulum_config({"kind": "ilc_nlp", "w_alpha": w_alpha, "w_smooth": w_smooth})
    )
    problem = experiment.problem
    rng = np.random.default_rng(11)
    u = rng.uniform(-2, 2, (problem.N, 1))
    y = experiment.plant_model.simulate(u, experiment.plant_x0)[1]
    alpha, _ = law.estimate(u, y, "test")
    miss = y - problem.nominal.simulate(u, problem.x0)[1]  # the model's own simulation
    D = np.diff(np.eye(problem.N), axis=0)
    normal = (1 + w_alpha) * np.eye(problem.N) + w_smooth * D.T @ D
    expected = np.linalg.solve(normal, miss)
    assert np.abs(miss).max() > 1e-2
    assert np.abs(alpha - expected).max() < 1e-8 * np.abs(miss).max()


def test_on_a_linear_pair_ilc_nlp_makes_ilc_qps_updates_and_reaches_its_fixed_point():
    qp = ilctrack.run(validate(chain_config({"kind": "ilc_qp", "max_iterations": 6}), "c"))
    nlp = ilctrack.run(validate(chain_config({"kind": "ilc_nlp", "max_iterations": 6}), "c"))
    a, b = np.array(qp.error_history), np.array(nlp.error_history)
    assert a[-1] < 1e-4 * a[0]  # 0.2 per update
    assert np.abs(a - b).max() < 1e-7 * a[0], (a, b)
    scale = np.abs(qp.inputs[-1]).max()
    # the inputs to IPOPT's tolerance on the outputs times the conditioning of G (the
    # chain's inverse amplifies: 2e-6 measured)
    assert np.abs(qp.inputs - nlp.inputs).max() < 2e-5 * scale
    # with weights, on an LTI model step (b) is norm-optimal ILC with Q = 1, R = w_du,
    # S = w_u: min ||e_k - G du||^2 + w_du ||du||^2 + w_u ||u_k + du||^2 (alpha_k = y_k -
    # G u_k): the same iterates; with w_u = 0 the same fixed point e = 0 by a slower path
    for w_du, w_u in ((2e-3, 0.0), (1e-3, 1e-4)):
        controller = {"max_iterations": 12, "tolerance": 1e-12}
        nlp = chain_config({"kind": "ilc_nlp", "w_du": w_du, "w_u": w_u, **controller})
        no = chain_config({"kind": "ilc_norm_optimal", "Q": 1.0, "R": w_du, "S": w_u, **controller})
        damped, reference = ilctrack.run(validate(nlp, "c")), ilctrack.run(validate(no, "c"))
        d, r = np.array(damped.error_history), np.array(reference.error_history)
        assert np.abs(d - r).max() < 1e-7 * d[0], (d, r)
        assert np.abs(damped.inputs - reference.inputs).max() < 2e-5 * scale
        assert d[1] > 1.2 * a[1]  # slower than ILC-QP
    assert d[-1] > 1e-3 * d[0]  # w_u > 0 moves the fixed point off e = 0


@pytest.mark.slow
def test_on_the_pendulum_ilc_nlp_converges_like_the_ltv_path():
    """The NLP (IPOPT) and ILC-QP's Newton inversion of the model solve one equation:
    the same trials; norm-optimal ILC on the linearisations beside them."""
    runs = {}
    for kind, extra in (("ilc_qp", {}), ("ilc_nlp", {}), ("ilc_norm_optimal", {"R": 1e-8})):
        cfg = validate(pendulum_config({"kind": kind, "tolerance": 1e-5, **extra}), kind)
        runs[kind] = ilctrack.run(cfg)
    for kind, result in runs.items():
        assert result.converged, (kind, result.status, result.message)
        assert result.error_history[-1] < 1e-5
    qp, nlp = runs["ilc_qp"].error_history, runs["ilc_nlp"].error_history
    assert len(nlp) == len(qp)
    assert np.abs(np.subtract(qp, nlp)).max() < 1e-6 * qp[0]
    assert all(b < a for a, b in zip(nlp, nlp[1:], strict=False))
    assert abs(len(runs["ilc_norm_optimal"].error_history) - len(qp)) <= 2
    diagnostics = runs["ilc_nlp"].diagnostics
    assert max(diagnostics["estimation_residual"]) < 1e-8
    assert all(n >= 1 for n in diagnostics["control_iterations"])


@pytest.mark.slow
def test_input_and_output_limits_hold():
    """An output limit below the top of the swing and input limits that bind: each input
    inside its limits exactly, each corrected prediction inside the output limit (to
    IPOPT's tolerance), and the learned output at the limit where the reference is above
    it."""
    controller = {"kind": "ilc_nlp", "output_limits": [-0.1, 0.5], "max_iterations": 8}
    data = pendulum_config(controller)
    data["input_limits"] = [-2.6, 2.6]
    cfg, experiment, law = built(data)
    result = ilctrack.run(cfg)
    assert result.status.value in ("converged", "max_iterations"), result.message
    assert np.abs(result.inputs).max() <= 2.6
    assert np.isclose(np.abs(result.inputs[2:]).max(), 2.6, atol=1e-6)  # they bind
    k = len(result.error_history) - 2  # the last update: u_k -> u_{k+1}
    alpha, _ = law.estimate(result.inputs[k], result.outputs[k], "test")
    predicted = law.model_output(result.inputs[k + 1]) + alpha
    assert predicted.max() <= 0.5 + 1e-6 and predicted.min() >= -0.1 - 1e-6
    assert result.outputs[-1].max() == pytest.approx(0.5, abs=2e-3)


def test_check_contraction_says_not_applicable_with_the_local_figures_beside():
    cfg = validate(pendulum_config({"kind": "ilc_nlp"}), "p")
    report = ilctrack.check_contraction(cfg)
    assert report.verdict.status == "not_applicable" and report.verdict.exit_code == 4
    assert "nonlinear program" in report.verdict.reason
    assert report.system == "linearisation" and 0 < report.paper.norm_2 < 1


def test_learns_inside_mpc_ilc_on_a_linear_model_and_refuses_what_it_cannot():
    cfg = ilctrack.load_config(
        "configs/mpc_ilc.yaml",
        overrides=["controller.learning={kind: ilc_nlp}", "controller.max_iterations=3"],
    )
    result = ilctrack.run(cfg)
    norm_optimal = ilctrack.run(
        ilctrack.load_config("configs/mpc_ilc.yaml", overrides=["controller.max_iterations=3"])
    )
    assert result.error_history[0] == pytest.approx(norm_optimal.error_history[0], rel=1e-12)
    assert result.error_history[-1] < 0.05 * result.error_history[0]
    with pytest.raises(
        ValueError,
        match=r"^configs/mpc_ilc.yaml: controller.learning.w_alpha: ilc_nlp inside",
    ):
        ilctrack.load_config(
            "configs/mpc_ilc.yaml", overrides=["controller.learning={kind: ilc_nlp, w_alpha: 0.1}"]
        )


def test_shipped_config_validates_and_compares():
    cfg = ilctrack.load_config(
        "configs/pendulum_ilc_nlp.yaml", overrides=["controller.max_iterations=2"]
    )
    assert cfg.controller.kind == "ilc_nlp"
    table = ilctrack.compare([cfg])
    assert "ILC-NLP" in table.markdown()


@pytest.mark.slow
def test_a_sweep_runs_ilc_nlp_beside_ilc_qp(tmp_path):
    """`ilctrack sweep` over the plant's mass with ilc_nlp and ilc_qp: each point ends as
    a run of its config does, and the two laws' final errors agree (the same updates)."""
    import csv

    import yaml
    from typer.testing import CliRunner

    from ilctrack.cli.app import app
    from tests.conftest import CONFIGS

    controllers = [
        {"kind": kind, "init": "zeros", "max_iterations": 3, "tolerance": 1e-3}
        for kind in ("ilc_nlp", "ilc_qp")
    ]
    sweep = {
        "base": str(CONFIGS / "pendulum_ilc_nlp.yaml"),
        "axes": {"plant.parameters.m": {"values": [1.1, 1.3]}, "controller": controllers},
        "random": {"draws": 0, "seed": 1},
    }
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(sweep))
    out = CliRunner().invoke(
        app, ["sweep", str(path), "--workers", "1", "--results-dir", str(tmp_path / "out")]
    )
    assert out.exit_code == 0, out.output
    (table,) = (tmp_path / "out").glob("*/sweep.csv")
    rows = list(csv.DictReader(table.open()))
    assert len(rows) == 4
    final = {(r["controller"], r["plant.parameters.m"]): float(r["final_error"]) for r in rows}
    for m in ("1.1", "1.3"):
        # IPOPT's tolerance against Newton's on the model: 1.3e-6 relative measured
        assert final["ilc_nlp", m] == pytest.approx(final["ilc_qp", m], rel=1e-4)


@pytest.mark.slow
def test_on_the_arm_two_inputs_two_outputs_ilc_nlp_makes_ilc_qps_trials():
    """The shipped arm (2 torques, 2 angles, nonlinear, under its joint servo): ILC-NLP's
    trials are ILC-QP's (0.12, 0.023, 0.0034, 8.0e-4, ..., measured), a check of the
    multichannel layout of both NLPs on a nonlinear model. Its plant and masses are the
    shipped config's; a shorter move (0.12 rad) keeps it new and the run short."""
    overrides = [
        "reference.points=[[-1.5707963267948966, 0.0], [-1.4507963267948966, 0.1], "
        "[-1.4507963267948966, 0.1], [-1.5707963267948966, 0.0]]",
        "controller.max_iterations=4",
        "controller.tolerance=1e-7",  # four updates each, whatever the servo's speed
        "duration=1.0",
        "reference.times=[0.0, 0.35, 0.65, 1.0]",
    ]
    runs = {
        kind: ilctrack.run(
            ilctrack.load_config(
                "configs/arm_ilc_qp.yaml", overrides=[*overrides, f"controller.kind={kind}"]
            )
        )
        for kind in ("ilc_qp", "ilc_nlp")
    }
    qp, nlp = (np.array(runs[k].error_history) for k in ("ilc_qp", "ilc_nlp"))
    assert len(qp) == len(nlp) == 5
    assert qp[-1] < 0.1 * qp[0]
    assert np.abs(qp - nlp).max() < 1e-6 * qp[0], (qp, nlp)
