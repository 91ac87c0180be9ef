"""Issue 19 item 7: output on the user's own configs says what happened and does not
assume the paper: compare's paper columns, the run summary after max_iterations, and a
change of law by ``--set controller.kind=...`` (the rule a sweep's kind axis uses)."""

import json
import re
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.config.load import validate
from ilctrack.paper.configs import is_paper_setup, paper_config
from ilctrack.sweeps.spec import resolve_point

runner = CliRunner()


def own_config(kind: str = "ilc_qp", gain: float = 0.9) -> dict:
    """A paper-shaped config on another plant (velocity gain ``gain``), 3 s, from zeros."""
    data = paper_config(kind)
    data.update(name=f"own_{kind}", duration=3.0)
    data.pop("collocation")
    data["plant"]["A"] = [[0, gain, 0, 0], [0, 0, 0, 0], [0, 0, 0, gain], [0, 0, 0, 0]]
    if "init" in data["controller"]:
        data["controller"]["init"] = "zeros"
    return data


def write(tmp_path: Path, data: dict, name: str) -> Path:
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def invoke(*args) -> object:
    return runner.invoke(app, [str(a) for a in args])


# --- compare: the paper's columns for the paper's setup only -----------------------------


@pytest.mark.slow
def test_compare_own_configs_has_no_paper_columns_unless_asked(tmp_path):
    configs = [write(tmp_path, own_config(k), k) for k in ("ilc_qp",)]
    plain = invoke("compare", *configs, "--json", "-q", "--results-dir", tmp_path / "a")
    assert plain.exit_code == 0, plain.output
    summary = json.loads(plain.stdout)
    assert all("paper_convergence" not in row for row in summary["rows"])
    table = (Path(summary["folder"]) / "table.md").read_text()
    assert "Paper:" not in table
    header, rule, *body = table.splitlines()
    cells = len(re.split(r"(?<!\\)\|", header)) - 2  # "\|" is a | inside a cell
    assert rule.count("---") == cells == len(re.split(r"(?<!\\)\|", body[0])) - 2
    human = invoke("compare", *configs, "--results-dir", tmp_path / "b")
    assert human.exit_code == 0 and "paper" not in human.stdout.lower()

    asked = invoke("compare", *configs, "--paper", "--json", "-q", "--results-dir", tmp_path / "c")
    assert asked.exit_code == 0, asked.output
    rows = json.loads(asked.stdout)["rows"]
    assert [r["paper_convergence"] for r in rows] == ["< 10 iterations"]
    assert (
        "Paper: convergence" in (Path(json.loads(asked.stdout)["folder"]) / "table.md").read_text()
    )


@pytest.mark.slow
def test_compare_paper_configs_shows_the_paper_columns(tmp_path):
    configs = []
    for kind in ("ilc_qp", "ilc_lqr"):
        data = paper_config(kind)
        data["signals"]["outputs"][0]["name"] = "px"  # names do not change the experiment
        data["controller"]["tolerance"] = 0.02  # nor does a law's own parameter
        configs.append(write(tmp_path, data, kind))
    result = invoke("compare", *configs, "--json", "-q", "--results-dir", tmp_path / "r")
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)["rows"]
    assert [r["paper_model_required"] for r in rows] == ["Less Accurate"] * 2


@pytest.mark.parametrize(
    "change",
    [
        "plant.A.0.1=0.81",
        "duration=9.9",
        "x0=[0, 0, 0.1, 0]",
        "input_limits=null",
        "reference.kind=figure_eight",
        "nominal.A.2.3=1.01",
    ],
)
def test_paper_setup_is_the_experiment_not_the_names(change):
    from ilctrack.config.load import apply_override

    data = paper_config("ilc_qp")
    assert is_paper_setup(validate(data, "paper"))
    apply_override(data, change)
    assert not is_paper_setup(validate(data, change))


# --- the run summary says what happened ----------------------------------------------------


def _text(output: str) -> str:
    """The summary table's words, its borders and cell wrapping undone."""
    return " ".join(output.replace("│", " ").split())


@pytest.mark.slow
def test_run_summary_says_why_there_is_no_iteration_count(tmp_path):
    config = write(tmp_path, own_config("ilc_qp", gain=0.5), "slow")
    stopped = invoke(
        "run", config, "--set", "controller.max_iterations=2", "--results-dir", tmp_path
    )
    assert stopped.exit_code == 0, stopped.output
    # |1 - g| = 0.5 a trial from e_0 = 0.4: 0.1 after 2 updates, above 0.01
    assert "still above tolerance after 2 updates (max_iterations)" in _text(stopped.stdout)
    done = invoke(
        "run",
        write(tmp_path, own_config("mpc"), "mpc"),
        "--set",
        "controller.iterations=2",
        "--results-dir",
        tmp_path,
    )
    assert done.exit_code == 0, done.output
    assert "does not learn (2 planned trials ran)" in _text(done.stdout)
    converged = invoke("run", config, "--results-dir", tmp_path, "--json")
    metrics = json.loads(converged.stdout)["metrics"]
    assert f"{metrics['iterations']} (updates to reach tolerance)" in _text(converged.stderr)


# --- --set controller.kind: a change of law, as a sweep's kind axis makes it ---------------


@pytest.mark.parametrize("order", ["kind first", "kind last"])
def test_set_controller_kind_keeps_the_new_laws_fields_and_says_what_it_dropped(tmp_path, order):
    data = own_config("ilc_qp")
    data["controller"].update(max_iterations=7, tolerance=0.05)
    config = write(tmp_path, data, "own")
    sets = ["--set", "controller.kind=mpc", "--set", "controller.horizon=12"]
    if order == "kind last":
        sets = sets[2:] + sets[:2]
    result = invoke(
        "run",
        config,
        *sets,
        "--set",
        "controller.iterations=2",
        "--json",
        "--results-dir",
        tmp_path / "r",
    )
    assert result.exit_code == 0, result.output
    assert (
        "dropped the ilc_qp controller's fields that mpc does not have: init, max_iterations"
        in result.stderr
    )
    folder = Path(json.loads(result.stdout)["folder"])
    resolved = yaml.safe_load((folder / "config.yaml").read_text())["controller"]
    assert resolved["kind"] == "mpc" and resolved["horizon"] == 12
    assert resolved["tolerance"] == 0.05  # a field both laws have is kept
    # what the sweep makes of a controller.kind axis on the same base
    point = resolve_point(
        data, {"controller.kind": "mpc", "controller.horizon": 12, "controller.iterations": 2}
    )
    assert (
        validate(point, "point").controller.model_dump()
        == validate({**data, "controller": resolved}, "run").controller.model_dump()
    )


def test_set_controller_kind_to_an_unknown_law_is_one_line(tmp_path):
    result = invoke(
        "validate", write(tmp_path, own_config(), "own"), "--set", "controller.kind=pid"
    )
    assert result.exit_code == 2
    assert result.output.count("\n") == 1 and "controller.kind" in result.output
