"""The controller protocol and the registry: every law behind one seam, state as data."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.controllers import REGISTRY
from ilctrack.core.protocol import Request, Trial, load_state, save_state
from ilctrack.experiment.plant import SimulatedPlant
from ilctrack.experiment.runner import run_experiment
from tests.conftest import build, make_config, make_law


def test_every_kind_of_the_schema_is_registered_and_described():
    from ilctrack.config.experiment import ExperimentConfig

    schema = ExperimentConfig.model_json_schema()
    kinds = {
        d["properties"]["kind"]["const"]
        for d in schema["$defs"].values()
        if "kind" in d.get("properties", {}) and "const" in d["properties"]["kind"]
    }
    assert set(REGISTRY) <= kinds
    for kind, spec in REGISTRY.items():
        assert spec.kind == kind and spec.config.model_fields["kind"].default == kind
        assert spec.equation and spec.model_required and spec.plant_access and spec.label


def test_laws_command_lists_every_kind_with_its_parameters():
    result = CliRunner().invoke(app, ["laws", "--json"])
    assert result.exit_code == 0, result.output
    laws = {law["kind"]: law for law in json.loads(result.stdout)}
    assert set(laws) == set(REGISTRY)
    qp = {p["name"]: p for p in laws["ilc_qp"]["parameters"]}
    assert qp["solver"]["default"] == "direct" and qp["tolerance"]["default"] == 0.01
    assert "G_nominal" in laws["ilc_qp"]["equation"]
    assert laws["ilc_mf"]["model_required"].startswith("none")
    text = CliRunner().invoke(app, ["laws"])
    assert text.exit_code == 0 and "ilc_lqr" in text.output and "dlqr" in text.output


def run_by_hand(cfg, stop_after=None, state_file=None):
    """The generic loop written out: trial, requests, update; optionally the law's state
    is saved after ``stop_after`` updates and a NEW law object continues from the file."""
    problem, plant = build(cfg)
    law = make_law(cfg)
    u, state = law.start()
    errors = []
    for k in range(law.max_trials):
        y = plant.run(u)
        e = problem.reference - y
        errors.append(np.abs(e).max())
        if errors[-1] < cfg.controller.tolerance or k == law.max_trials - 1:
            break
        trial = Trial(u=u, y=y, e=e)
        requests = law.requests(state, trial)
        assert all(isinstance(r, Request) for r in requests)
        update = law.update(state, trial, tuple(plant.run(r.u) for r in requests))
        u, state = update.plan, update.state
        if stop_after is not None and k + 1 == stop_after:
            save_state(state_file, state)
            law = make_law(cfg)  # a new process would build it again from the config
            state = load_state(state_file)
    return errors, plant.trials


@pytest.mark.parametrize("kind", ["ilc_qp", "ilc_lqr", "ilc_mf"])
def test_the_loop_by_hand_equals_the_runner(kind):
    cfg = make_config(kind, "controller.max_iterations=12")
    result = run_experiment(cfg)
    errors, trials = run_by_hand(cfg)
    np.testing.assert_allclose(errors, result.error_history, rtol=1e-12)
    assert trials == result.plant_trials


@pytest.mark.parametrize("kind", ["ilc_qp", "ilc_mf"])
def test_a_laws_state_saved_and_restored_continues_the_same_iteration(kind, tmp_path):
    # x0 != 0: model-free ILC keeps the measured free response in its state
    cfg = make_config(kind, "controller.max_iterations=12", "x0=[0.05, 0, -0.05, 0]")
    straight, trials = run_by_hand(cfg)
    resumed, resumed_trials = run_by_hand(cfg, stop_after=4, state_file=tmp_path / "s.npz")
    assert resumed == straight  # bit for bit
    assert resumed_trials == trials  # the free response is not measured again


def test_state_files_hold_only_plain_arrays(tmp_path):
    state = {"free": None, "step": 0.5, "u_prev": np.arange(6.0).reshape(3, 2)}
    save_state(tmp_path / "s.npz", state)
    with np.load(tmp_path / "s.npz", allow_pickle=False) as data:
        assert all(data[name].dtype == float for name in data.files)
    back = load_state(tmp_path / "s.npz")
    assert back["free"] is None and float(back["step"]) == 0.5
    np.testing.assert_array_equal(back["u_prev"], state["u_prev"])


def test_the_model_free_law_never_sees_the_plant():
    # It is built from the problem alone; every experiment goes through the loop's source.
    cfg = make_config("ilc_mf", "controller.max_iterations=3")
    calls = []

    class CountingPlant(SimulatedPlant):
        def run(self, u):
            calls.append(u.copy())
            return super().run(u)

    problem, plant = build(cfg)
    from ilctrack.experiment.build import build_experiment

    source = CountingPlant(build_experiment(cfg).plant_model, problem.x0)
    result = run_experiment(cfg, source=source)
    assert result.plant_trials == len(calls) == 1 + 2 * 3
    # every second experiment is the time-reversed error of the trial before it
    e0 = result.reference - result.outputs[0]
    np.testing.assert_allclose(calls[1], e0[::-1])


def test_mpc_policy_sees_the_measured_state_not_the_plant():
    cfg = make_config("mpc", "controller.iterations=1")
    seen = []
    policy = make_law(cfg).start()[0]
    original = policy.__call__

    class Spy:
        def reset(self):
            policy.reset()

        def __call__(self, k, measurement):
            seen.append(np.array(measurement))
            return original(k, measurement)

    problem, plant = build(cfg)
    u, y = plant.run_closed_loop(Spy(), problem.N)
    assert len(seen) == problem.N and seen[0].shape == (4,)
    np.testing.assert_allclose(seen[0], 0)
    result = run_experiment(cfg)
    np.testing.assert_allclose(u, result.inputs[0], atol=1e-9)
