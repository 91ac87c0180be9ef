"""The real CLI, driven with typer's CliRunner on configs written into tmp_path."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.experiment.runner import run_experiment
from ilctrack.paper.configs import paper_config
from tests.conftest import make_config, velocity_gain_plant

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def only_folder(results: Path) -> Path:
    folders = [p for p in results.iterdir() if not p.name.startswith(".")]
    assert len(folders) == 1, folders
    return folders[0]


def test_run_writes_a_complete_result_folder(tmp_path, write_config):
    config = write_config(paper_config("ilc_qp"))
    result = invoke("run", config, "--results-dir", tmp_path / "res")
    assert result.exit_code == 0, result.output
    folder = only_folder(tmp_path / "res")
    assert folder.name.endswith("-ilc_qp") and folder.name[:8].isdigit()
    names = {p.name for p in folder.iterdir()}
    assert {
        "config.yaml",
        "metrics.json",
        "trials.npz",
        "trajectory.png",
        "error.png",
        "inputs.png",
    } <= names
    metrics = json.loads((folder / "metrics.json").read_text())
    expected = run_experiment(make_config("ilc_qp"))
    assert metrics["controller"] == "ilc_qp" and metrics["status"] == "converged"
    assert metrics["converged"] is True and metrics["iterations"] == 3
    np.testing.assert_allclose(metrics["error_history"], expected.error_history, rtol=1e-9)
    assert metrics["plant_trials"] == 4 and metrics["tolerance"] == 0.01
    assert metrics["norm"] == "inf" and metrics["wall_time_s"] > 0
    assert set(metrics["versions"]) >= {"ilctrack", "numpy", "scipy", "cvxpy"}
    trials = np.load(folder / "trials.npz")
    assert trials["u"].shape == (4, 100, 2) and trials["y"].shape == (4, 100, 2)
    # the resolved config reproduces the run
    resolved = yaml.safe_load((folder / "config.yaml").read_text())
    assert resolved["controller"]["kind"] == "ilc_qp" and resolved["collocation"]["waypoints"]


def test_set_overrides_reach_the_run(tmp_path, write_config):
    config = write_config(paper_config("ilc_qp"))
    result = invoke(
        "run",
        config,
        "--results-dir",
        tmp_path / "res",
        "--set",
        "controller.tolerance=1e-4",
        "--set",
        "name=tight",
    )
    assert result.exit_code == 0, result.output
    metrics = json.loads((only_folder(tmp_path / "res") / "metrics.json").read_text())
    assert metrics["tolerance"] == 1e-4 and metrics["name"] == "tight"
    assert metrics["iterations"] == 6  # 0.4 * 0.2^k < 1e-4 first at k = 6 (0.2^5 gives 1.3e-4)


def test_diverging_run_is_a_result_not_a_crash(tmp_path, write_config):
    data = paper_config("ilc_qp")
    data["plant"] = velocity_gain_plant(3.0)  # I - G_a G_n^{-1} = -2 I
    data["controller"]["growth_window"] = 0  # the bound alone (sustained growth: elsewhere)
    result = invoke("run", write_config(data), "--results-dir", tmp_path / "res")
    assert result.exit_code == 0, result.output
    metrics = json.loads((only_folder(tmp_path / "res") / "metrics.json").read_text())
    assert metrics["status"] == "diverged" and metrics["converged"] is False
    assert metrics["iterations"] is None
    history = metrics["error_history"]
    np.testing.assert_allclose(np.array(history[1:]) / history[:-1], 2.0, rtol=1e-6)
    assert history[-1] > 1e6 * history[0] >= history[-2]


def test_non_finite_errors_are_null_in_metrics(tmp_path, write_config):
    data = paper_config("ilc_lqr")  # no solver in the loop to give up first
    data["plant"] = velocity_gain_plant(1e200)
    data["controller"]["divergence_factor"] = 1e300
    result = invoke("run", write_config(data), "--results-dir", tmp_path / "res")
    assert result.exit_code == 0, result.output
    text = (only_folder(tmp_path / "res") / "metrics.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    metrics = json.loads(text)
    assert metrics["status"] == "diverged" and metrics["error_history"][-1] is None
    assert all(e is not None for e in metrics["error_history"][:-1])
    assert metrics["final_error"] is None


@pytest.mark.parametrize("gain,code", [(0.8, 0), (1.9, 0), (2.5, 1)])
def test_check_contraction_exit_code_and_json(write_config, gain, code):
    data = paper_config("ilc_qp")
    data["plant"] = velocity_gain_plant(gain)
    result = invoke("check-contraction", write_config(data), "--json")
    assert result.exit_code == code, result.output
    report = json.loads(result.output)
    assert report["norm_2"] == pytest.approx(abs(1 - gain), rel=1e-8)
    assert report["norm_inf"] == pytest.approx(abs(1 - gain), rel=1e-8)
    assert report["spectral_radius"] == pytest.approx(abs(1 - gain), rel=1e-8)
    assert report["guaranteed"] is (code == 0)


def test_check_contraction_text_says_what_each_norm_guarantees(write_config):
    result = invoke("check-contraction", write_config(paper_config("ilc_lqr")))
    assert result.exit_code == 0
    assert "monotonic" in result.output and "asymptotic" in result.output
    assert "ilc_lqr law" in result.output


def test_compare_writes_table_json_and_plot(tmp_path, write_config):
    qp = write_config(paper_config("ilc_qp"), "qp.yaml")
    lqr = write_config(paper_config("ilc_lqr"), "lqr.yaml")
    result = invoke("compare", qp, lqr, "--results-dir", tmp_path / "res")
    assert result.exit_code == 0, result.output
    folder = only_folder(tmp_path / "res")
    data = json.loads((folder / "compare.json").read_text())
    assert [row["kind"] for row in data["rows"]] == ["ilc_qp", "ilc_lqr"]
    assert [row["iterations"] for row in data["rows"]] == [3, 3]
    assert [row["plant_trials"] for row in data["rows"]] == [4, 4]
    table = (folder / "table.md").read_text()
    assert "| ILC-QP |" in table and "3 iterations" in table
    assert (folder / "error_vs_iteration.png").stat().st_size > 0
    assert len(list((folder / "runs").iterdir())) == 2


def test_compare_draws_each_runs_figures_only_when_asked(tmp_path, write_config):
    from ilctrack.results.run_folder import RUN_FILES

    data = paper_config("ilc_qp")
    data.pop("collocation")
    data["controller"] = {"kind": "ilc_pd", "init": "zeros", "max_iterations": 2, "kp": 0.3}
    data["controller"].update(kd=0.0, tolerance=1e-9)
    pd = write_config(data, "pd.yaml")
    data["controller"]["kp"] = 0.6
    pd2 = write_config(data, "pd2.yaml")
    figures = {name for name in RUN_FILES if name.endswith(".png")}
    for extra, expected in (((), set()), (("--run-figures",), figures)):
        results = tmp_path / f"res{len(extra)}"
        result = invoke("compare", pd, pd2, "-q", "--results-dir", results, *extra)
        assert result.exit_code == 0, result.output
        folder = only_folder(results)
        assert (folder / "error_vs_iteration.png").stat().st_size > 0
        runs = sorted((folder / "runs").iterdir())
        assert len(runs) == 2
        for run in runs:
            names = {p.name for p in run.iterdir()}
            assert names & figures == expected
            assert set(RUN_FILES) - figures <= names  # config, metrics, trials always
            check = invoke("run", "--check", run, "-q")
            assert check.exit_code == 0, check.output


def test_compare_without_arguments_runs_the_papers_four(tmp_path):
    result = invoke("compare", "--results-dir", tmp_path, "--set", "controller.tolerance=0.05")
    assert result.exit_code == 0, result.output
    rows = json.loads((only_folder(tmp_path) / "compare.json").read_text())["rows"]
    assert [row["kind"] for row in rows] == ["mpc", "ilc_qp", "ilc_lqr", "ilc_mf"]
    assert rows[0]["convergence"] == "no convergence" and rows[0]["plant_trials"] == 10
    assert [row["tolerance"] for row in rows] == [0.05] * 4
    # a key that only some of the four have is refused, naming the one that lacks it
    result = invoke("compare", "--set", "controller.max_iterations=3")
    assert result.exit_code == 2
    assert "paper setup (mpc): controller.max_iterations: unknown key" in result.output


def test_validate_and_schema(write_config):
    result = invoke("validate", write_config(paper_config("mpc")))
    assert result.exit_code == 0 and "valid" in result.output
    schema = json.loads(invoke("schema").output)
    assert "plant" in schema["properties"] and schema["additionalProperties"] is False


def broken(**changes):
    data = paper_config("ilc_qp")
    for key, value in changes.items():
        node = data
        *path, last = key.split("__")
        for part in path:
            node = node[part]
        node[last] = value
    return data


BAD = {
    "unknown key": (
        broken(controller__tolerence=0.1),
        "controller.tolerence: unknown key; did you mean 'tolerance'?",
    ),
    "wrong matrix shape": (
        broken(plant__A=[[0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1]]),
        "plant.A: must be square (nstates x nstates), got 3x4",
    ),
    "B does not fit A": (
        broken(plant__B=[[0, 0], [1, 0], [0, 0]]),
        "plant.B: must have nstates = 4 rows",
    ),
    "ragged rows": (
        broken(plant__C=[[1, 0, 0, 0], [0, 0, 1]]),
        "plant.C: rows have different lengths",
    ),
    "not a number": (broken(dt="fast"), "dt: input should be a valid number, got 'fast'"),
    "negative dt": (broken(dt=-0.1), "dt: input should be greater than 0"),
    "duration not a multiple": (broken(duration=10.05), "duration: must be a whole multiple of dt"),
    "nan": (
        broken(controller__tolerance=float("nan")),
        "controller.tolerance: input should be a finite number",
    ),
    "bad kind": (broken(controller__kind="pid"), "controller.kind: 'pid' is not one of"),
    "limits reversed": (broken(input_limits=[5, -5]), "input_limits: min must not exceed max"),
    "nominal size": (
        broken(nominal__A=[[0]], nominal__B=[[1]], nominal__C=[[1]]),
        "nominal: must have the plant's dimensions",
    ),
    "x0 length": (broken(x0=[0, 0]), "x0: must have nstates = 4 entries, got 2"),
    "missing": (
        {k: v for k, v in paper_config("ilc_qp").items() if k != "name"},
        "name: required, but missing",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_config_is_one_line_and_exit_2(write_config, case):
    data, message = BAD[case]
    path = write_config(data)
    for command in ("run", "validate", "check-contraction"):
        result = invoke(command, path)
        assert result.exit_code == 2, (command, result.output)
        lines = result.output.strip().splitlines()
        assert len(lines) == 1, result.output
        assert "Traceback" not in result.output
        assert lines[0].startswith(f"error: {path}: "), lines[0]
        assert message in lines[0], lines[0]


def test_broken_yaml_names_line_and_column(write_config):
    path = write_config("name: x\ndt: [0.1\nplant: {}\n")
    result = invoke("run", path)
    assert result.exit_code == 2
    assert "invalid YAML: line" in result.output and "column" in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_missing_file_and_bad_override(tmp_path, write_config):
    result = invoke("run", tmp_path / "nope.yaml")
    assert (
        result.exit_code == 2
        and result.output.strip() == f"error: {tmp_path / 'nope.yaml'}: no such file"
    )
    result = invoke("run", write_config(paper_config("mpc")), "--set", "controller.horizon")
    assert result.exit_code == 2 and "expected KEY=VALUE" in result.output
    result = invoke("run", write_config(paper_config("mpc")), "--set", "controller.horizon=500")
    assert (
        result.exit_code == 2 and "controller.horizon: 500 steps exceeds the trial" in result.output
    )


def test_a_solver_failure_is_recorded_in_metrics(tmp_path, write_config):
    data = paper_config("dc")
    data["input_limits"] = [-0.1, 0.1]  # too tight to reach the waypoints
    result = invoke("run", write_config(data), "--results-dir", tmp_path / "res")
    assert result.exit_code == 0, result.output
    metrics = json.loads((only_folder(tmp_path / "res") / "metrics.json").read_text())
    assert metrics["status"] == "solver_failed" and metrics["solver_status"] == "infeasible"
    assert metrics["error_history"] == [] and metrics["final_error"] is None
    assert metrics["message"] == "direct collocation: the solver reported infeasible"


def test_unwritable_results_dir(tmp_path, write_config):
    blocker = tmp_path / "file"
    blocker.write_text("")
    result = invoke("run", write_config(paper_config("dc")), "--results-dir", blocker / "sub")
    assert result.exit_code == 2 and "--results-dir" in result.output


@pytest.mark.parametrize(
    "args,message",
    [
        (["run", "--bogus"], "error: No such option: --bogus (see: ilctrack run --help)"),
        (["nosuch"], "error: No such command 'nosuch'. (see: ilctrack --help)"),
        (["check-contraction"], "error: Missing argument 'config'."),
    ],
)
def test_usage_errors_of_the_program_are_one_line(args, message):
    # The real program (CliRunner bypasses ilctrack.cli.app.main, which formats these).
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-m", "ilctrack", *args], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [done.stderr.strip()]
    assert done.stderr.startswith(message)
