"""trials.npz stored (the default) or deflated (run --compress): the same arrays, and
run --check and export read both."""

import zipfile

import numpy as np
import pytest
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.paper.configs import paper_config

runner = CliRunner()


def _config(write_config):
    data = paper_config("ilc_qp")
    data.pop("collocation")
    data["dt"] = 0.02  # N = 500, a plant and length not in the repo's configs
    data["plant"]["A"] = [[0, 0.9, 0, 0], [0, -0.2, 0, 0], [0, 0, 0, 0.75], [0, 0, 0, 0]]
    data["controller"] = {"kind": "ilc_pd", "init": "zeros", "max_iterations": 4}
    data["controller"].update(kp=0.5, kd=0.0, tolerance=1e-9, growth_window=0)
    return write_config(data)


def _run(config, results, *extra):
    result = runner.invoke(app, ["run", str(config), "-q", "--results-dir", str(results), *extra])
    assert result.exit_code == 0, result.output
    (folder,) = [p for p in results.iterdir() if not p.name.startswith(".")]
    return folder


@pytest.mark.slow
def test_stored_and_deflated_trials_hold_the_same_arrays_and_both_check(tmp_path, write_config):
    config = _config(write_config)
    stored = _run(config, tmp_path / "stored")
    deflated = _run(config, tmp_path / "deflated", "--compress")
    kinds = {}
    for name, folder in (("stored", stored), ("deflated", deflated)):
        with zipfile.ZipFile(folder / "trials.npz") as archive:
            kinds[name] = {info.compress_type for info in archive.infolist()}
    assert kinds == {"stored": {zipfile.ZIP_STORED}, "deflated": {zipfile.ZIP_DEFLATED}}
    with np.load(stored / "trials.npz") as a, np.load(deflated / "trials.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for key in a.files:
            assert np.array_equal(a[key], b[key]), key
        assert a["u"].shape == (5, 500, 2)
    for folder in (stored, deflated):
        check = runner.invoke(app, ["run", "--check", str(folder), "-q"])
        assert check.exit_code == 0, check.output
        export = runner.invoke(app, ["export", str(folder), "-q"])
        assert export.exit_code == 0, export.output
    csv = {f: (f / "csv" / "trial-004.csv").read_text() for f in (stored, deflated)}
    assert csv[stored] == csv[deflated] and csv[stored].count("\n") > 500


def test_check_refuses_compress(tmp_path):
    result = runner.invoke(app, ["run", "--check", str(tmp_path), "--compress"])
    assert result.exit_code == 2 and "no --compress" in result.output
