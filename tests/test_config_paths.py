"""Issue 19 item 6: one rule for the files a config names (``reference.path``,
``disturbance.repeating.file``): a relative path is relative to the config file, whatever
the working directory, for ``run``, ``validate``, ``run --check`` and a sweep's base."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.paper.configs import paper_config
from ilctrack.sweeps.spec import parse_sweep, run_point, tasks

runner = CliRunner()
LEVEL = [0.3, -0.2]  # m/s^2 on the two inputs


def _config(disturbance: dict) -> dict:
    """ILC-QP on the paper's model from zeros, 3 s, with an input disturbance; the plant's
    velocity gain 0.9 is not the paper's."""
    data = paper_config("ilc_qp")
    data.update(duration=3.0, disturbance={"repeating": {"at": "input", **disturbance}})
    data["plant"]["A"] = [[0, 0.9, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0.9], [0, 0, 0, 0]]
    data["controller"].update(init="zeros", max_iterations=3)
    return data


@pytest.fixture
def layout(tmp_path, monkeypatch):
    """configs/ holds the config and its CSV; the working directory is another folder."""
    folder = tmp_path / "configs"
    folder.mkdir()
    np.savetxt(folder / "dist.csv", np.tile(LEVEL, (30, 1)), delimiter=",")
    (folder / "samples.yaml").write_text(
        yaml.safe_dump(_config({"kind": "samples", "file": "dist.csv"}))
    )
    (folder / "constant.yaml").write_text(
        yaml.safe_dump(_config({"kind": "constant", "value": LEVEL}))
    )
    work = tmp_path / "elsewhere"
    work.mkdir()
    monkeypatch.chdir(work)
    return folder


def _metrics(config: Path, results: Path) -> dict:
    result = runner.invoke(app, ["run", str(config), "--json", "-q", "--results-dir", str(results)])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


@pytest.mark.slow
def test_samples_file_is_relative_to_the_config_not_the_working_directory(layout, tmp_path):
    assert not (Path.cwd() / "dist.csv").exists()
    validated = runner.invoke(app, ["validate", str(layout / "samples.yaml")])
    assert validated.exit_code == 0, validated.output
    samples = _metrics(layout / "samples.yaml", tmp_path / "r1")
    # the same disturbance given as a constant: the file was read, and read right
    constant = _metrics(layout / "constant.yaml", tmp_path / "r2")
    np.testing.assert_allclose(
        samples["metrics"]["error_history"], constant["metrics"]["error_history"], rtol=1e-12
    )
    # ... and it matters: without it the errors differ
    plain = _config({"kind": "constant", "value": 0.0})
    (layout / "plain.yaml").write_text(yaml.safe_dump(plain))
    undisturbed = _metrics(layout / "plain.yaml", tmp_path / "r3")
    assert undisturbed["metrics"]["error_history"][0] != pytest.approx(
        samples["metrics"]["error_history"][0], rel=1e-3
    )
    # the result folder keeps the file's absolute path: --check works from anywhere
    folder = Path(samples["folder"])
    kept = yaml.safe_load((folder / "config.yaml").read_text())
    assert kept["disturbance"]["repeating"]["file"] == str((layout / "dist.csv").resolve())
    check = runner.invoke(app, ["run", "--check", str(folder)])
    assert check.exit_code == 0, check.output


def test_a_missing_samples_file_names_the_field_and_the_path(layout):
    data = _config({"kind": "samples", "file": "nowhere.csv"})
    (layout / "missing.yaml").write_text(yaml.safe_dump(data))
    result = runner.invoke(app, ["validate", str(layout / "missing.yaml")])
    assert result.exit_code == 2
    line = result.output.strip()
    assert "\n" not in line and "disturbance.repeating.file" in line
    assert str(layout / "nowhere.csv") in line


def test_sweep_base_reads_its_files_relative_to_the_base_config(layout, tmp_path):
    sweep_file = tmp_path / "sweeps" / "gain.yaml"
    sweep_file.parent.mkdir()
    sweep_file.write_text(
        f"base: {layout / 'samples.yaml'}\naxes:\n  plant.A.0.1: [0.9]\n"
        "  plant.A.2.3: {same_as: plant.A.0.1}\n"
    )
    sweep = parse_sweep(sweep_file.read_text(), str(sweep_file), base_dir=sweep_file.parent)
    (task,) = tasks(sweep)
    assert task.config is not None, task.error
    row = run_point(task.config)
    constant = _metrics(layout / "constant.yaml", tmp_path / "r")
    assert row["final_error"] == pytest.approx(constant["metrics"]["final_error"], rel=1e-12)
