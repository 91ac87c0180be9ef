"""Ill-conditioned plants and growing runs: causes named, no untrustworthy number shown."""

import numpy as np
import pytest
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.experiment.runner import run_experiment
from tests.conftest import make_config, velocity_gain_plant
from tests.test_contraction import triple_integrator


@pytest.mark.parametrize("gain", [2.1, 2.3])
def test_sustained_growth_is_reported_as_diverged_within_a_few_trials(gain):
    # I - G_a G_n^{-1} = (1 - gain) I: the error grows by |1 - gain| each trial.
    result = run_experiment(make_config("ilc_qp", plant=velocity_gain_plant(gain)))
    history = np.asarray(result.error_history)
    np.testing.assert_allclose(history[1:] / history[:-1], gain - 1, rtol=1e-6)
    assert result.status == "diverged" and len(history) == 11  # 10 rising trials
    assert result.message.startswith("sustained growth: the error rose at each of the last 10")
    assert f"{(gain - 1) ** 10:.3g} times the first" in result.message


def test_growth_window_zero_keeps_the_old_bound_only():
    cfg = make_config(
        "ilc_qp",
        "controller.growth_window=0",
        "controller.max_iterations=20",
        plant=velocity_gain_plant(2.1),
    )
    result = run_experiment(cfg)
    assert result.status == "max_iterations" and len(result.error_history) == 21


def test_a_transient_that_turns_is_not_growth():
    # the paper's model-free run rises up to 3 trials in a row but converges
    result = run_experiment(make_config("ilc_mf"))
    assert result.status == "converged"


@pytest.mark.parametrize("solver", ["direct", "clarabel"])
def test_ilc_qp_on_an_ill_conditioned_model_names_the_cause(solver):
    cfg = make_config(
        "ilc_qp",
        "controller.init=zeros",
        f"controller.solver={solver}",
        plant=triple_integrator(0.8),
        nominal=triple_integrator(1.0),
        x0=None,
    )
    result = run_experiment(cfg)
    assert result.status == "solver_failed" and result.solver_status == "ill_conditioned"
    assert result.message.startswith("ILC-QP update 1: ill-conditioned (G_nominal is ill-cond")
    assert "infeasible" not in result.message
    assert len(result.error_history) == 1  # trial 0 ran; no untrustworthy update applied


def test_condition_estimate_matches_numpy_on_the_paper_model():
    from tests.conftest import build

    problem, _ = build(make_config("ilc_qp"))
    estimate = problem.G.condition_estimate()
    exact = np.linalg.cond(problem.G.matrix, 1)
    assert exact / 3 <= estimate <= exact * 1.0001  # LAPACK's estimate is a lower bound


def test_a_collocation_run_is_completed_not_max_iterations():
    assert run_experiment(make_config("dc")).status == "completed"
    assert run_experiment(make_config("mpc", "controller.iterations=1")).status == "completed"


def test_an_inaccurate_solve_is_a_status_not_a_stray_warning(recwarn):
    # OSQP on MPC with Q = 1e8 stops "inaccurate" (cvxpy warns "Solution may be inaccurate"
    # on stderr, with a source path): the status says it, and the warning is not shown.
    cfg = make_config(
        "mpc",
        "controller.backend=cvxpy",
        "controller.solver=osqp",
        "controller.iterations=1",
        "controller.Q=1e8",
    )
    result = run_experiment(cfg)
    assert result.status == "solver_failed" and result.solver_status == "inaccurate"
    assert not [w for w in recwarn if "inaccurate" in str(w.message)]


def test_one_entry_is_singular(write_config):
    from ilctrack.paper.configs import paper_config

    data = paper_config("dc")
    data["x0"] = [0.0]
    result = CliRunner().invoke(app, ["validate", str(write_config(data))])
    assert "x0: must have nstates = 4 entries, got 1" in result.output
    siso = {"A": [[-1.0]], "B": [[1.0]], "C": [[1.0]]}
    data.update(plant=siso, nominal=siso, x0=[0.0, 1.0])
    del data["signals"]
    data["reference"] = {"kind": "samples", "values": [[0.0]] * 100}
    result = CliRunner().invoke(app, ["validate", str(write_config(data))])
    assert "x0: must have nstates = 1 entry, got 2" in result.output
