"""mpc_ilc: MPC with a feedforward learned on the closed loop.

Every figure is derived a second way: the closed loop's lifted map T by impulse trials of
the real policy on the plant (not by ilctrack.core.closed_loop), the error of the next trial
by the iteration operator applied to the last one, and the floors against plain ILC and
plain MPC run on the same disturbed plant.
"""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

import ilctrack
from ilctrack.cli.app import app
from ilctrack.config.load import validate
from ilctrack.controllers import mpc_ilc
from ilctrack.core.signals import lift
from ilctrack.criterion.contraction import check_contraction
from ilctrack.experiment.build import build_experiment
from ilctrack.experiment.plant import SimulatedPlant
from ilctrack.paper.configs import paper_config

# the noisy, disturbed setup of the comparison in docs/mpc-that-copes.md
DISTURBED = {
    "measurement_noise": {"sigma": 0.002},
    "repeating": {
        "at": "output",
        "kind": "sinusoid",
        "amplitude": [0.02, 0.01],
        "frequency_hz": 0.3,
    },
    "trial_varying": {"at": "input", "sigma": 0.05},
}


def config(controller: dict, **top):
    data = paper_config("mpc")
    data["controller"] = controller
    data.update(top)
    return validate(data, "test")


def impulse_map(cfg) -> np.ndarray:
    """T_actual measured: column (j, i) is y(unit feedforward on input i at sample j) minus
    y(no feedforward), each a closed-loop trial of the real policy on the actual plant."""
    experiment = build_experiment(cfg)
    problem = experiment.problem
    loop = mpc_ilc.feedback(cfg.controller, problem)
    plant = SimulatedPlant(experiment.plant_model, experiment.plant_x0)
    N, m = problem.N, problem.nominal.ninputs
    base = plant.run_closed_loop(loop.policy(np.zeros((N, m))), N)[1]
    columns = []
    for j in range(N):
        for i in range(m):
            f = np.zeros((N, m))
            f[j, i] = 1.0
            columns.append(lift(plant.run_closed_loop(loop.policy(f), N)[1] - base))
    return np.array(columns).T


def errors_2(result) -> np.ndarray:
    return np.array([np.linalg.norm(lift(result.reference - y)) for y in result.outputs])


@pytest.mark.parametrize(
    "learning", [{"kind": "ilc_qp"}, {"kind": "ilc_norm_optimal"}, {"kind": "ilc_mf"}]
)
def test_error_falls_to_tolerance_on_the_paper_setup(learning):
    """From plain MPC's 0.12 (trial 0 is plain MPC, bit for bit) to below 1e-3."""
    cfg = config({"kind": "mpc_ilc", "max_iterations": 20, "tolerance": 1e-3, "learning": learning})
    result = ilctrack.run(cfg)
    plain = ilctrack.run(config({**paper_config("mpc")["controller"], "iterations": 1}))
    assert result.error_history[0] == plain.error_history[0]
    assert result.converged and result.error_history[-1] < 1e-3
    if learning["kind"] != "ilc_mf":  # model-based: the 2-norm falls at every trial
        assert np.all(np.diff(errors_2(result)) < 0)


def test_the_learning_law_is_given_the_nominal_closed_loop():
    """T_nominal of the learning law equals the impulse trials of the policy on the
    nominal model (plant := nominal), with an observer in the loop too."""
    for mpc in ({"kind": "mpc"}, {"kind": "mpc_offset_free"}):
        cfg = config(
            {"kind": "mpc_ilc", "mpc": mpc},
            plant=paper_config("mpc")["nominal"],
            duration=3.0,
            input_limits=None,
        )
        problem = build_experiment(cfg).problem
        loop = mpc_ilc.feedback(cfg.controller, problem)
        T = mpc_ilc.learned_problem(problem, loop).nominal.lifted(problem.N)
        np.testing.assert_allclose(T, impulse_map(cfg), rtol=0, atol=1e-9 * np.abs(T).max())


@pytest.mark.parametrize(
    "learning",
    [{"kind": "ilc_pd", "kp": 0.6, "kd": 0.2}, {"kind": "ilc_gradient", "beta_fraction": 0.8}],
)
@pytest.mark.parametrize("gain, horizon", [(0.8, 20), (0.65, 8), (1.2, 30)])
def test_the_contraction_figure_is_the_iteration_that_runs(learning, gain, horizon):
    """For a linear learning law, e_{k+1} = (I - T_actual L) e_k trial after trial, with
    T_actual measured by impulse trials; check-contraction states that operator's norms."""
    plant = paper_config("mpc")["plant"]
    plant = {**plant, "A": (np.array(plant["A"]) / 0.8 * gain).tolist()}
    cfg = config(
        {
            "kind": "mpc_ilc",
            "max_iterations": 4,
            "tolerance": 1e-12,
            "mpc": {"kind": "mpc", "horizon": horizon},
            "learning": learning,
        },
        plant=plant,
        duration=4.0,
        input_limits=None,
    )
    T_actual = impulse_map(cfg)
    result = ilctrack.run(cfg)
    experiment = build_experiment(cfg)
    learned = mpc_ilc.learns_on(cfg.controller, experiment.problem, experiment.plant_model)
    L = learned.spec.operator.learning_matrix(learned.params, learned.problem)
    M = np.eye(len(T_actual)) - T_actual @ L
    errors = [lift(result.reference - y) for y in result.outputs]
    for before, after in zip(errors, errors[1:], strict=False):
        np.testing.assert_allclose(after, M @ before, atol=1e-9 * np.abs(before).max())
    report = check_contraction(cfg)
    assert report.system == "closed_loop" and report.learner == learning["kind"]
    np.testing.assert_allclose(report.law_operator.norm_2, np.linalg.norm(M, 2), rtol=1e-8)
    np.testing.assert_allclose(report.law_operator.norm_inf, np.abs(M).sum(axis=1).max(), rtol=1e-8)


def test_the_paper_figure_bounds_ilc_qp_on_the_closed_loop():
    """||I - T_a T_n^-1||_2 from check-contraction equals the figure of the measured T_a
    and the learned T_n, and bounds ILC-QP's ratio ||e_{k+1}||_2 / ||e_k||_2."""
    cfg = config(
        {
            "kind": "mpc_ilc",
            "max_iterations": 5,
            "tolerance": 1e-12,
            "learning": {"kind": "ilc_qp"},
        },
        duration=4.0,
        input_limits=None,
    )
    T_actual = impulse_map(cfg)
    problem = build_experiment(cfg).problem
    loop = mpc_ilc.feedback(cfg.controller, problem)
    T_nominal = mpc_ilc.learned_problem(problem, loop).nominal.lifted(problem.N)
    figure = np.linalg.norm(np.eye(len(T_actual)) - T_actual @ np.linalg.inv(T_nominal), 2)
    report = check_contraction(cfg)
    np.testing.assert_allclose(report.paper.norm_2, figure, rtol=1e-6)
    assert report.guaranteed
    ratios = np.diff(np.log(errors_2(ilctrack.run(cfg))))
    assert np.all(np.exp(ratios) <= figure * (1 + 1e-9))


@pytest.mark.parametrize(
    "seed, gain, horizon",
    [(1, 0.8, 20), (5, 0.7, 12), (11, 1.15, 30)],
)
def test_below_plain_ilc_and_plain_mpc_under_a_trial_varying_disturbance(seed, gain, horizon):
    """Feedback rejects the trial-varying input disturbance, learning the repeating
    output disturbance and the mismatch: the noise-free error floor of MPC + ILC is
    below plain ILC's (norm-optimal, same law, open loop) and plain MPC's."""
    plant = paper_config("mpc")["plant"]
    plant = {**plant, "A": (np.array(plant["A"]) / 0.8 * gain).tolist()}
    top = {"plant": plant, "disturbance": DISTURBED, "seed": seed}
    mpc = {"kind": "mpc", "horizon": horizon, "Q": 10.0, "R": 0.1}

    def floor(controller):
        history = ilctrack.run(config(controller, **top)).noise_free_error_history
        return float(np.mean(history[-5:]))

    learned = floor({"kind": "mpc_ilc", "max_iterations": 14, "tolerance": 1e-6, "mpc": mpc})
    ilc = floor({"kind": "ilc_norm_optimal", "init": "dc", "max_iterations": 14, "tolerance": 1e-6})
    plain = floor({**mpc, "iterations": 15})
    assert learned < 0.25 * ilc
    assert learned < 0.25 * plain


def test_same_seed_same_numbers():
    controller = {"kind": "mpc_ilc", "max_iterations": 4, "learning": {"kind": "ilc_mf"}}
    runs = [
        ilctrack.run(config(controller, disturbance=DISTURBED, seed=seed)) for seed in (3, 3, 4)
    ]
    np.testing.assert_array_equal(runs[0].outputs, runs[1].outputs)
    np.testing.assert_array_equal(runs[0].inputs, runs[1].inputs)
    assert runs[0].error_history == runs[1].error_history
    assert runs[0].error_history != runs[2].error_history


@pytest.mark.parametrize("step, per_update", [("bb", 1), ("bb_safeguarded", 2)])
def test_every_experiment_is_a_counted_closed_loop_trial(step, per_update):
    """Model-free learning on the closed loop: one adjoint trial per update (two with the
    safeguarded step), plus the zero-feedforward trial of the free response, which under
    MPC is never zero (the loop tracks the reference)."""
    controller = {
        "kind": "mpc_ilc",
        "max_iterations": 5,
        "tolerance": 1e-9,
        "learning": {"kind": "ilc_mf", "step": step},
    }
    result = ilctrack.run(config(controller))
    updates = len(result.error_history) - 1
    assert result.plant_trials == len(result.error_history) + per_update * updates + 1


def test_learning_gain_acts_on_the_feedforward():
    """gamma = 0.5 halves the first feedforward (the first update starts from zero)."""

    def first(gain):
        cfg = config({"kind": "mpc_ilc", "max_iterations": 1, "learning_gain": gain})
        return ilctrack.run(cfg).diagnostics["max_abs_feedforward"][0]

    np.testing.assert_allclose(first(0.5), 0.5 * first(1.0), rtol=1e-12)


def test_with_an_observer_or_offset_free_mpc_in_the_loop():
    for mpc in (
        {"kind": "mpc", "observer": {"process_noise": 1e-4, "measurement_noise": 1e-4}},
        {"kind": "mpc_offset_free"},
    ):
        cfg = config({"kind": "mpc_ilc", "max_iterations": 15, "tolerance": 1e-3, "mpc": mpc})
        result = ilctrack.run(cfg)
        assert result.converged, (mpc, result.error_history)


def run_cli(*args):
    return CliRunner().invoke(app, list(args))


@pytest.mark.parametrize(
    "controller, expected",
    [
        ({"kind": "mpc_ilc", "learning": {"kind": "ilc_qp", "init": "dc"}}, "learning.init"),
        (
            {"kind": "mpc_ilc", "learning": {"kind": "ilc_qp", "max_iterations": 3}},
            "set controller.max_iterations",
        ),
        (
            {"kind": "mpc_ilc", "mpc": {"kind": "mpc", "iterations": 3}},
            "set controller.max_iterations",
        ),
        ({"kind": "mpc_ilc", "mpc": {"kind": "mpc", "tolerance": 0.1}}, "mpc.tolerance"),
        ({"kind": "mpc_ilc", "learning": {"kind": "ilc_constrained"}}, "learning"),
        ({"kind": "mpc_ilc", "mpc": {"kind": "mpc", "horizon": 500}}, "controller.mpc.horizon"),
        ({"kind": "mpc_ilc", "mpc": {"kind": "mpc", "R": -1.0}}, "controller.mpc.R"),
        (
            {"kind": "mpc_ilc", "learning": {"kind": "ilc_norm_optimal", "R": [1.0]}},
            "controller.learning.R",
        ),
    ],
)
def test_bad_sections_are_one_line_naming_the_field(tmp_path, controller, expected):
    import yaml

    data = paper_config("mpc")
    data["controller"] = controller
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    result = run_cli("validate", str(path))
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.output, result.output
    assert expected in lines[0], lines[0]


def test_an_mpc_that_does_not_stabilise_is_refused():
    """Learning on an unstable closed loop cannot work: named, before any trial."""
    cfg = config({"kind": "mpc_ilc"})
    problem = build_experiment(cfg).problem
    loop = mpc_ilc.feedback(cfg.controller, problem)
    assert np.abs(np.linalg.eigvals(mpc_ilc.learned_problem(problem, loop).nominal.A)).max() < 1
    unstable = {
        "A": [[1.2, 0.0], [0.0, 1.1]],
        "B": [[1.0, 0.0], [0.0, 1.0]],
        "C": [[1.0, 0.0], [0.0, 1.0]],
    }
    data = paper_config("mpc")
    del data["signals"], data["collocation"]
    # horizon 1 with a heavy input weight cannot hold an unstable model
    data |= {"plant": unstable, "nominal": unstable, "x0": [0.0, 0.0]}
    data["controller"] = {"kind": "mpc_ilc", "mpc": {"kind": "mpc", "horizon": 1, "R": 1e4}}
    with pytest.raises(ValueError, match="controller.mpc: the MPC does not stabilise"):
        build_experiment(validate(data, "test"))


def test_a_learning_session_refuses_closed_loop_laws(tmp_path):
    result = run_cli("learn", "init", "configs/mpc_ilc.yaml", "--session", str(tmp_path / "s"))
    assert result.exit_code == 2, result.output
    assert "closed loop" in result.output


ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def disturbed_compare_command() -> list[str]:
    import re
    import shlex

    from tests.conftest import page_with

    page = page_with("# MPC that copes with mismatch\n")  # docs/mpc-that-copes.md
    block = re.search(r"```sh\n(\.venv/bin/ilctrack compare configs/mpc\.yaml .*?)```", page, re.S)
    assert block, "docs/mpc-that-copes.md has the disturbed comparison"
    return shlex.split(block.group(1).replace("\\\n", " "))[2:]


def test_the_documented_comparison_is_the_tested_setup_and_its_table_is_generated():
    """docs/mpc-that-copes.md's command sets exactly DISTURBED (seed 1) on every config, and
    its tables are docs/figures/mpc_copes.md's, whose MPC + ILC-NO floor a run reproduces."""
    from ilctrack.config.load import load_config

    args = disturbed_compare_command()
    configs = [a for a in args if a.endswith(".yaml")]
    overrides = [args[i + 1] for i, a in enumerate(args) if a == "--set"]
    for path in configs:
        cfg = load_config(ROOT / path, overrides)
        assert cfg.disturbance.model_dump(exclude_none=True) == validate(
            {**paper_config("mpc"), "disturbance": DISTURBED}, "t"
        ).disturbance.model_dump(exclude_none=True)
        assert cfg.seed == 1
    generated = (ROOT / "docs/figures/mpc_copes.md").read_text()
    from tests.conftest import page_with

    page = page_with("# MPC that copes with mismatch\n")
    page_rows = [line for line in page.splitlines() if line.startswith("| ")]
    for table in generated.split("### ")[1:]:
        rows = [line for line in table.splitlines() if line.startswith("| ")]
        for row in rows:
            if not any(f"| `{mf}`" in row for mf in ("ilc_mf", "mpc_ilc_mf")):
                assert row in page, row
                continue
            # model-free counts and errors move with the machine's rounding (the BB step,
            # docs/figures/reproducibility.md): only the law, config and status must agree
            head = "|".join(row.split("|")[:4]) + "|"
            assert any(line.startswith(head) for line in page_rows), head
    cfg = load_config(ROOT / "configs/mpc_ilc.yaml", overrides)
    floor = np.mean(ilctrack.run(cfg).noise_free_error_history[-5:])
    disturbed = generated.split("### noisy and disturbed")[1]
    row = next(line for line in disturbed.splitlines() if line.startswith("| MPC + ILC-NO |"))
    assert f"| {floor:.3g} |" in row, (floor, row)


def test_a_sweep_point_runs_mpc_ilc_with_its_label_and_closed_loop_figures():
    """A sweep runs every law: the row of an mpc_ilc point names its learning law and
    carries eq. 47 of the closed loops (check-contraction's figures)."""
    from ilctrack.results.metrics import config_dump
    from ilctrack.sweeps.spec import run_point

    cfg = config({"kind": "mpc_ilc", "max_iterations": 3, "learning": {"kind": "ilc_mf"}})
    row = run_point(config_dump(cfg))
    assert row["label"] == "MPC + ILC-MF" and row["status"] in ("converged", "max_iterations")
    assert row["eq47_norm_2"] == check_contraction(cfg).paper.norm_2


def test_the_learned_feedforward_is_kept_and_replays_the_last_trial(tmp_path):
    """The artifact `feedforward` is the last trial's: applied with the same MPC on the
    plant it gives that trial's output again, and it is written to trials.npz."""
    cfg = config({"kind": "mpc_ilc", "max_iterations": 3, "tolerance": 1e-9})
    result = ilctrack.run(cfg)
    f = result.artifacts["feedforward"]
    experiment = build_experiment(cfg)
    loop = mpc_ilc.feedback(cfg.controller, experiment.problem)
    plant = SimulatedPlant(experiment.plant_model, experiment.plant_x0)
    u, y = plant.run_closed_loop(loop.policy(f), experiment.problem.N)
    np.testing.assert_array_equal(y, result.outputs[-1])
    np.testing.assert_array_equal(u, result.inputs[-1])
    assert np.abs(f).max() == result.diagnostics["max_abs_feedforward"][-1]
    from ilctrack.results.run_folder import write_run

    folder = write_run(result, tmp_path)
    with np.load(folder / "trials.npz") as data:
        np.testing.assert_array_equal(data["feedforward"], f)


def test_mpc_ilc_learns_with_any_registered_learning_law_constrained_included():
    # mpc_ilc composes with the registry: ilc_constrained (never listed in mpc_ilc) learns
    # the feedforward on the closed loop, its rate limit holding on every learned f
    import ilctrack
    from ilctrack.controllers import REGISTRY
    from ilctrack.controllers.mpc_ilc import LEARNER_SPECS

    assert set(LEARNER_SPECS) == {
        k for k, s in REGISTRY.items() if s.learning and not s.closed_loop
    }
    cfg = ilctrack.load_config(
        "configs/mpc_ilc.yaml",
        overrides=[
            "controller.learning={kind: ilc_constrained, rate_limit: 0.5}",
            "controller.max_iterations=6",
        ],
    )
    result = ilctrack.run(cfg)
    plain = ilctrack.run(ilctrack.load_config("configs/mpc.yaml"))
    assert result.error_history[0] == pytest.approx(plain.error_history[0], rel=1e-12)
    assert result.error_history[-1] < 0.05 * result.error_history[0]
    f = result.artifacts["feedforward"]
    assert np.abs(np.diff(f, axis=0)).max() <= 0.5 + 1e-6
    label = REGISTRY["mpc_ilc"].label_for(cfg.controller)
    assert label == f"MPC + {REGISTRY['ilc_constrained'].label}"
