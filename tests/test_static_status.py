"""Issue 19 item 3: a controller that does not learn (mpc of every kind, dc) runs every
planned trial and ends `completed`, never `converged`, whatever its tolerance; metrics'
``on_target`` says whether the last trial's error is below it."""

import json
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from ilctrack.cli.app import app
from tests.conftest import velocity_gain_plant

runner = CliRunner()
CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def static_config(name: str, tolerance: float) -> dict:
    """A shipped config on a plant not in the repository (velocity gain 0.9, a 4 s
    trial), with 3 planned trials for the MPC kinds."""
    data = yaml.safe_load((CONFIGS / f"{name}.yaml").read_text())
    data["plant"] = velocity_gain_plant(0.9)
    data["duration"] = 4.0
    data["controller"]["tolerance"] = tolerance
    if name != "dc":
        data.pop("collocation", None)
    if "iterations" in data["controller"]:
        data["controller"]["iterations"] = 3
    return data


@pytest.mark.parametrize("name", ["mpc", "mpc_offset_free", "mpc_output_feedback", "dc"])
@pytest.mark.parametrize("tolerance", [1e3, 1e-9])
def test_static_controllers_end_completed_after_every_planned_trial(tmp_path, name, tolerance):
    data = static_config(name, tolerance)
    config = tmp_path / f"{name}.yaml"
    config.write_text(yaml.safe_dump(data))
    result = runner.invoke(
        app, ["run", str(config), "--results-dir", str(tmp_path / "r"), "--json"]
    )
    assert result.exit_code == 0, result.output
    metrics = json.loads(result.stdout)["metrics"]
    planned = data["controller"].get("iterations", 1)
    assert metrics["status"] == "completed" and metrics["converged"] is False
    assert metrics["iterations"] is None
    assert metrics["trials"] == planned == len(metrics["error_history"])
    # on_target from the recorded history, independently of the runner
    assert metrics["on_target"] is (metrics["error_history"][-1] < tolerance)
    assert metrics["on_target"] is (tolerance > 1)


def test_learning_laws_still_converge_and_report_on_target(tmp_path):
    data = yaml.safe_load((CONFIGS / "ilc_qp.yaml").read_text())
    data["plant"] = velocity_gain_plant(0.9)
    data["duration"] = 4.0
    data.pop("collocation", None)
    data["controller"]["init"] = "zeros"
    config = tmp_path / "ilc.yaml"
    config.write_text(yaml.safe_dump(data))
    result = runner.invoke(
        app, ["run", str(config), "--results-dir", str(tmp_path / "r"), "--json"]
    )
    assert result.exit_code == 0, result.output
    metrics = json.loads(result.stdout)["metrics"]
    assert metrics["status"] == "converged" and metrics["on_target"] is True
    assert metrics["iterations"] == len(metrics["error_history"]) - 1
