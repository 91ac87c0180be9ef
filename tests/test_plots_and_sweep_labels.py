"""Issue 19 item 7: figures carry the units ``signals:`` gives, model-free runs can be drawn
against the trials on the plant, and a sweep axis may have a ``label:`` that its summary and
figures use instead of the dotted key."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

import ilctrack
from ilctrack.cli.app import app
from ilctrack.paper.configs import paper_config
from ilctrack.sweeps.spec import parse_sweep
from ilctrack.sweeps.table import summary_markdown

runner = CliRunner()


def own(kind: str, gain: float = 0.9, **controller) -> dict:
    """The paper's shape on another plant (velocity gain ``gain``), 3 s, from zeros, with
    signals of another machine (a force input, outputs in mm)."""
    data = paper_config(kind)
    data.update(name=f"own_{kind}", duration=3.0)
    data.pop("collocation")
    data["plant"]["A"] = [[0, gain, 0, 0], [0, 0, 0, 0], [0, 0, 0, gain], [0, 0, 0, 0]]
    data["controller"].update(init="zeros", **controller)
    data["signals"] = {
        "outputs": [{"name": "x", "unit": "mm"}, {"name": "z", "unit": "mm"}],
        "inputs": [{"name": "F_x", "unit": "N"}, {"name": "F_z", "unit": "N"}],
    }
    return data


def test_figures_carry_the_units_of_signals():
    result = ilctrack.run(ilctrack.load_config(own("ilc_qp")))
    figures = result.plot()
    assert figures["inputs"].axes[0].get_ylabel() == "input [N]"
    assert figures["error"].axes[0].get_ylabel().endswith("[mm]")
    assert [ax.get_ylabel() for ax in figures["path"].axes] == ["x [mm]", "z [mm]"]
    compared = ilctrack.compare([ilctrack.load_config(own("ilc_qp"))]).plot()
    assert compared.axes[0].get_ylabel() == "max |e| (inf-norm) [mm]"
    from ilctrack.plots.session import session_figure  # learn status's progress.png

    cfg = ilctrack.load_config(own("ilc_qp"))
    reference = np.zeros((cfg.steps, 2))
    figure = session_figure(
        cfg, [0.4, 0.04], reference=reference, last_measured=None, last_trial=None, status=None
    )
    assert figure.axes[0].get_ylabel() == "max |e| (inf-norm) [mm]"
    # mixed units: none is claimed
    mixed = own("ilc_qp")
    mixed["signals"]["inputs"][1]["unit"] = "N m"
    assert (
        ilctrack.run(ilctrack.load_config(mixed)).plot()["inputs"].axes[0].get_ylabel() == "input"
    )


@pytest.mark.slow
def test_model_free_runs_drawn_against_plant_trials(tmp_path):
    mf = ilctrack.run(ilctrack.load_config(own("ilc_mf", max_iterations=6)))
    qp = ilctrack.run(ilctrack.load_config(own("ilc_qp")))
    K = len(mf.error_history)
    # x0 = 0: each update runs one time-reversed experiment, then the next trial
    assert mf.plant_trials_at == [2 * k + 1 for k in range(K)]
    assert mf.plant_trials_at[-1] == mf.plant_trials
    assert qp.plant_trials_at == list(range(1, len(qp.error_history) + 1))
    assert qp.plant_trials_at[-1] == qp.plant_trials
    # the error figure: trials below, plant trials on a second axis for the model-free run
    error_ax = mf.plot()["error"].axes[0]
    assert len(error_ax.child_axes) == 1
    assert "plant" in error_ax.child_axes[0].get_xlabel()
    assert qp.plot()["error"].axes[0].child_axes == []
    from ilctrack.plots.runs import plot_compare

    fig = plot_compare([mf, qp], against="plant_trial")
    lines = [line for line in fig.axes[0].lines if line.get_marker() == "o"]
    np.testing.assert_array_equal(lines[0].get_xdata(), mf.plant_trials_at)
    np.testing.assert_array_equal(lines[1].get_xdata(), qp.plant_trials_at)
    assert "plant" in fig.axes[0].get_xlabel()
    # through the CLI
    configs = []
    for data in (own("ilc_mf", max_iterations=6), own("ilc_qp")):
        configs.append(tmp_path / f"{data['name']}.yaml")
        configs[-1].write_text(yaml.safe_dump(data))
    args = ["compare", *map(str, configs), "--against", "plant-trial", "--json", "-q"]
    result = runner.invoke(app, [*args, "--results-dir", str(tmp_path / "r")])
    assert result.exit_code == 0, result.output
    assert (Path(json.loads(result.stdout)["folder"]) / "error_vs_iteration.png").stat().st_size
    bad = runner.invoke(app, ["compare", str(configs[0]), "--against", "time"])
    assert bad.exit_code == 2 and bad.output.count("\n") == 1 and "--against" in bad.output


def _sweep(tmp_path: Path, label_line: str) -> Path:
    base = tmp_path / "base.yaml"
    data = own("ilc_qp", max_iterations=20)
    data.pop("signals")
    base.write_text(yaml.safe_dump(data))
    path = tmp_path / "gain.yaml"
    path.write_text(
        f"base: {base}\naxes:\n  plant.A.0.1: {{values: [0.5, 1.5]{label_line}}}\n"
        "  plant.A.2.3: {same_as: plant.A.0.1}\n"
    )
    return path


def test_sweep_axis_label_names_the_axis_in_summary_and_figure(tmp_path):
    from ilctrack.sweeps.plots import plot_convergence_map
    from ilctrack.sweeps.run import categorical_axes, numeric_axes

    sweep = parse_sweep(_sweep(tmp_path, ", label: velocity gain").read_text(), "gain.yaml")
    assert sweep.labels == {"plant.A.0.1": "velocity gain"}
    assert [p["plant.A.0.1"] for p in sweep.points] == [0.5, 1.5]
    rows = [
        {
            "plant.A.0.1": g,
            "plant.A.2.3": g,
            "controller": "ilc_qp",
            "status": "converged",
            "iterations": 5,
            "key": f"k{g}",
        }
        for g in (0.5, 1.5)
    ]
    text = summary_markdown(rows, sweep)
    assert "velocity gain (`plant.A.0.1`)" in text
    fig = plot_convergence_map(
        rows, numeric_axes(sweep), categorical_axes(sweep), labels=sweep.column_labels()
    )
    assert fig.axes[0].get_xlabel() == "velocity gain"
    unlabelled = parse_sweep(_sweep(tmp_path, "").read_text(), "gain.yaml")
    assert unlabelled.labels == {}
    assert plot_convergence_map(rows, ["plant.A.0.1"], []).axes[0].get_xlabel() == "plant.A.0.1"


@pytest.mark.parametrize("label", [", label: 3", ", label: ''"])
def test_a_bad_axis_label_is_one_line_naming_the_axis(tmp_path, label):
    result = runner.invoke(app, ["sweep", str(_sweep(tmp_path, label))])
    assert result.exit_code == 2
    assert result.output.count("\n") == 1 and "plant.A.0.1: label" in result.output


@pytest.mark.slow
def test_sweep_cli_writes_the_label_into_its_summary(tmp_path):
    path = _sweep(tmp_path, ", label: velocity gain")
    result = runner.invoke(
        app, ["sweep", str(path), "--workers", "1", "--json", "--results-dir", str(tmp_path / "r")]
    )
    assert result.exit_code == 0, result.output
    folder = Path(json.loads(result.stdout)["folder"])
    summary = (folder / "summary.md").read_text()
    assert "velocity gain (`plant.A.0.1`)" in summary
    # |1 - g| = 0.5 for both gains: both converge, at the same iteration
    assert json.loads(result.stdout)["statuses"] == {"converged": 2}
    # compare on the sweep folder names each row by the axis's label
    compared = runner.invoke(app, ["compare", str(folder), "--json"])
    assert compared.exit_code == 0, compared.output
    names = sorted(row["name"] for row in json.loads(compared.stdout)["rows"])
    assert names == [
        "own_ilc_qp (velocity gain=0.5, plant.A.2.3=0.5)",
        "own_ilc_qp (velocity gain=1.5, plant.A.2.3=1.5)",
    ]
    iterations = {row["iterations"] for row in json.loads(compared.stdout)["rows"]}
    assert len(iterations) == 1
