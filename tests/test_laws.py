"""The controller protocol and the registry: every law behind one seam, state as data."""

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.controllers import REGISTRY
from ilctrack.core.protocol import load_state, save_state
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


@pytest.mark.parametrize("kind", sorted(REGISTRY))
def test_every_registered_law_runs_with_its_defaults_and_ends_as_it_declares(kind):
    # a law is its module: with only `kind` set it runs on the paper's setup, a learning
    # law stops by its rules, a static one runs every planned trial and ends completed
    import yaml

    from ilctrack import load_config

    data = yaml.safe_load(open("configs/ilc_qp.yaml"))
    own = Path(f"configs/{kind}.yaml")  # a law without defaults for every field (ilc_pd)
    data["controller"] = yaml.safe_load(own.read_text())["controller"] if own.exists() else {}
    data["controller"]["kind"] = kind
    spec = REGISTRY[kind]
    if spec.learning:
        data["controller"]["max_iterations"] = 2
    result = run_experiment(load_config(data))
    assert len(result.error_history) == spec.max_trials(load_config(data).controller)
    if spec.learning:
        assert result.status in ("converged", "max_iterations", "diverged")
        assert len(result.diagnostics.get("step_size", [])) <= 2
    else:
        assert result.status == "completed"
    assert spec.label_for(load_config(data).controller)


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


def run_asked(cfg, stop_after=None, folder=None):
    """The trial loop asked and told by hand on the simulated plant; optionally, after
    ``stop_after`` trials, the loop is saved to ``folder`` (JSON and npz, as a session
    saves it) and a NEW law and loop continue from the files, as a new process would."""
    from ilctrack.experiment.build import build_experiment
    from ilctrack.experiment.loop import TrialLoop
    from ilctrack.experiment.runner import law_loop, stop_rules

    experiment = build_experiment(cfg)
    _, plant = build(cfg)
    loop = law_loop(experiment, cfg.controller)
    N = experiment.problem.N
    while asks := loop.ask():
        assert all(ask.is_trial for ask in asks) or not any(ask.is_trial for ask in asks)
        loop.tell({ask.key: plant.run(ask.plan) for ask in asks})
        if stop_after is not None and asks[0].is_trial and asks[0].trial + 1 == stop_after:
            meta, arrays = loop.snapshot()
            (folder / "loop.json").write_text(json.dumps(meta))
            np.savez(folder / "loop.npz", **arrays)
            fresh = law_loop(experiment, cfg.controller)  # built again from the config
            with np.load(folder / "loop.npz", allow_pickle=False) as data:
                saved = {name: data[name] for name in data.files}
            loop = TrialLoop.restore(
                fresh.law,
                experiment.problem.reference,
                stop_rules(experiment, cfg.controller),
                json.loads((folder / "loop.json").read_text()),
                saved,
            )
    assert N == experiment.problem.reference.shape[0]
    return loop.history.errors, plant.trials, loop.status


def test_the_loop_asked_by_hand_equals_the_runner_and_the_errors_are_the_trials():
    cfg = make_config("ilc_qp", "controller.max_iterations=12")
    result = run_experiment(cfg)
    problem, plant = build(cfg)
    # every error of the history is the norm of r - y of the trial it records
    for u, y, size in zip(result.inputs, result.outputs, result.error_history, strict=True):
        np.testing.assert_allclose(plant.run(u), y, rtol=1e-12, atol=1e-15)
        assert size == np.abs(problem.reference - y).max()
    # ILC-QP on this plant: e_{k+1} = (1 - 0.8) e_k (the paper's Table 1), by the loop too
    errors, trials, status = run_asked(cfg)
    assert errors == result.error_history and status == result.status
    np.testing.assert_allclose(np.diff(np.log(errors)), np.log(0.2), rtol=1e-6)


@pytest.mark.parametrize("kind", ["ilc_qp", "ilc_lqr", "ilc_mf"])
def test_the_loop_asked_by_hand_equals_the_runner(kind):
    cfg = make_config(kind, "controller.max_iterations=12")
    result = run_experiment(cfg)
    errors, trials, status = run_asked(cfg)
    np.testing.assert_allclose(errors, result.error_history, rtol=1e-12)
    assert trials == result.plant_trials and status == result.status


@pytest.mark.parametrize("kind", ["ilc_qp", "ilc_mf"])
def test_a_laws_state_saved_and_restored_continues_the_same_iteration(kind, tmp_path):
    # x0 != 0: model-free ILC keeps the measured free response in its state
    cfg = make_config(kind, "controller.max_iterations=12", "x0=[0.05, 0, -0.05, 0]")
    straight, trials, status = run_asked(cfg)
    resumed, resumed_trials, resumed_status = run_asked(cfg, stop_after=4, folder=tmp_path)
    assert resumed == straight and resumed_status == status  # bit for bit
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


def test_a_law_added_after_the_others_works_everywhere_with_no_edit_elsewhere(tmp_path):
    # ilc_fir was added as one module and one registry line: it is listed by `laws`, runs,
    # learns inside mpc_ilc, runs in a learning session, sweeps and has a verdict
    import ilctrack
    from ilctrack.controllers.mpc_ilc import LEARNER_SPECS
    from ilctrack.sessions.inprocess import Session
    from ilctrack.sweeps.spec import load_sweep

    laws = json.loads(CliRunner().invoke(app, ["laws", "--json"]).stdout)
    assert "ilc_fir" in {law["kind"] for law in laws} and "ilc_fir" in LEARNER_SPECS
    cfg = ilctrack.load_config("configs/ilc_fir.yaml")
    result = run_experiment(cfg)
    assert result.status == "converged"
    inner = ilctrack.load_config(
        "configs/mpc_ilc.yaml",
        overrides=[
            "controller.learning={kind: ilc_fir, taps: [2.0], lead: 0}",
            "controller.max_iterations=4",
        ],
    )
    closed = run_experiment(inner)
    assert closed.error_history[-1] < closed.error_history[0]
    session = Session(cfg)
    _, plant = build(cfg)
    while not session.done:
        session.tell(plant.run(session.ask().plan))
    np.testing.assert_allclose(session.errors, result.error_history, rtol=1e-9)
    report = ilctrack.check_contraction(cfg)
    # its own operator I - G_actual L from the L its module declares, and the frequency
    # criterion of its time-invariant filter
    assert report.law_operator is not None and report.frequency is not None
    assert report.verdict.status in ("guaranteed", "not_guaranteed")
    sweep_file = tmp_path / "s.yaml"
    sweep_file.write_text(
        f"base: {Path('configs/ilc_fir.yaml').resolve()}\naxes:\n  controller.lead: [1, 2]\n"
    )
    sweep = load_sweep(sweep_file)
    assert len(sweep.points) == 2
