"""The public Python API and the command line for scripts: --json, --version, progress."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from ilctrack.cli.app import app
from tests.conftest import make_config

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()


def readme_python_example() -> str:
    """The README's notebook-style example (the first ```python block)."""
    match = re.search(r"```python\n(.*?)```", README, re.S)
    assert match, "the README has a python example"
    return match.group(1)


def test_the_readme_notebook_example_runs_and_keeps_the_users_backend(tmp_path):
    # A notebook user sets a backend first; ilctrack must not change it.
    code = "import matplotlib\nmatplotlib.use('svg')\n" + readme_python_example()
    code += "\nassert matplotlib.get_backend() == 'svg', matplotlib.get_backend()\n"
    code += "print('BACKEND', matplotlib.get_backend())\n"
    done = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert "BACKEND svg" in done.stdout


def test_api_run_result_has_times_figures_and_the_cli_numbers():
    import ilctrack

    cfg = ilctrack.load_config(
        ROOT / "configs/ilc_qp.yaml", overrides=["controller.tolerance=1e-3"]
    )
    assert cfg.controller.tolerance == 1e-3
    result = ilctrack.run(cfg)
    np.testing.assert_allclose(result.t_u, 0.1 * np.arange(100))
    np.testing.assert_allclose(result.t_y, 0.1 * np.arange(1, 101))
    # 0.4 * 0.2^k < 1e-3 first at k = 4
    assert result.iterations == 4 and result.status == "converged"
    figures = result.plot()
    assert set(figures) == {"path", "error", "inputs"}
    ax = figures["error"].axes[0]
    assert "inf-norm" in ax.get_ylabel()
    assert all(float(t).is_integer() for t in ax.get_xticks())
    from_dict = ilctrack.load_config(cfg.model_dump(mode="json"))
    assert from_dict == cfg


def test_api_arguments_are_keyword_only_and_errors_name_the_field():
    import ilctrack
    from ilctrack.config.load import ConfigError

    cfg = make_config("ilc_qp")
    with pytest.raises(TypeError):
        ilctrack.run(cfg, None)  # on_trial is keyword-only
    with pytest.raises(ConfigError, match="controller.tolerance"):
        ilctrack.load_config(cfg.model_dump(mode="json"), overrides=["controller.tolerance=-1"])
    assert re.fullmatch(r"\d+\.\d+\.\d+.*", ilctrack.__version__)
    assert set(ilctrack.laws()) >= {"mpc", "dc", "ilc_qp", "ilc_lqr", "ilc_mf"}


def test_api_compare_and_check_contraction():
    import ilctrack

    qp = make_config("ilc_qp")
    comparison = ilctrack.compare([qp, make_config("mpc", "controller.iterations=2")])
    assert [row["kind"] for row in comparison.rows] == ["ilc_qp", "mpc"]
    assert comparison.rows[0]["iterations"] == 3 and comparison.rows[1]["status"] == "completed"
    assert "| ILC-QP |" in comparison.markdown()
    report = ilctrack.check_contraction(qp)
    assert report.paper.norm_2 == pytest.approx(0.2, abs=1e-9) and report.guaranteed


def test_to_dataframe_has_a_row_per_trial_and_sample():
    pd = pytest.importorskip("pandas")
    import ilctrack

    result = ilctrack.run(make_config("ilc_qp"))
    frame = result.to_dataframe()
    assert isinstance(frame, pd.DataFrame) and len(frame) == 4 * 100
    last = frame[frame.trial == 3]
    np.testing.assert_allclose(last["x"], result.outputs[3][:, 0])
    np.testing.assert_allclose(last["a_y"], result.inputs[3][:, 1])
    np.testing.assert_allclose(last["t_y"], result.t_y)


def test_run_json_is_one_document_on_stdout(tmp_path, write_config):
    from ilctrack.paper.configs import paper_config

    config = write_config(paper_config("ilc_qp"))
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "ilctrack",
            "run",
            str(config),
            "--json",
            "--results-dir",
            str(tmp_path / "r"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    document = json.loads(done.stdout)  # nothing else on stdout
    assert document["metrics"]["iterations"] == 3
    assert Path(document["folder"]).is_dir()
    assert "ilctrack: ilc_qp" in done.stderr  # the human summary went to stderr


def test_a_run_piped_to_a_file_shows_progress_lines(tmp_path, write_config):
    from ilctrack.paper.configs import paper_config

    # MPC through cvxpy, 30 trials: several seconds, so at least one heartbeat (every 2 s)
    config = write_config(paper_config("mpc"))
    log = tmp_path / "log.txt"
    command = [sys.executable, "-m", "ilctrack", "run", str(config)]
    command += ["--set", "controller.iterations=30", "--set", "controller.backend=cvxpy"]
    command += ["--results-dir", str(tmp_path / "r")]
    with log.open("w") as stderr:
        done = subprocess.run(command, stdout=subprocess.DEVNULL, stderr=stderr, timeout=300)
    assert done.returncode == 0
    lines = log.read_text().splitlines()
    assert lines[0] == "mpc: started, at most 30 trials"
    pattern = r"mpc: trial \d+/30, error [0-9.e-]+, [0-9.]+ s elapsed, at most [0-9]+ s left"
    assert any(re.fullmatch(pattern, x) for x in lines), lines
    assert lines[-1].startswith("mpc: finished after 30 trials")


def test_heartbeat_prints_while_a_long_trial_runs(monkeypatch, capsys):
    # A plain line at least every HEARTBEAT_S seconds, even when no trial finishes.
    import time

    from ilctrack.cli import progress as cli

    monkeypatch.setattr(cli, "HEARTBEAT_S", 0.05)
    with cli.PlainProgress("slow", 3) as progress:
        time.sleep(0.3)
        progress.tick(1, "error 0.5")
    err = capsys.readouterr().err.splitlines()
    beats = [x for x in err if x.startswith("slow: trial 0/3")]
    assert len(beats) >= 2, err


@pytest.mark.parametrize(
    "args,key",
    [(["validate"], "valid"), (["compare"], "rows")],
)
def test_json_of_validate_and_compare(tmp_path, write_config, args, key):
    from ilctrack.paper.configs import paper_config

    config = write_config(paper_config("ilc_qp"))
    extra = ["--results-dir", str(tmp_path / "r")] if args[0] == "compare" else []
    result = CliRunner().invoke(app, [*args, str(config), "--json", "-q", *extra])
    assert result.exit_code == 0, result.output
    document = json.loads(result.stdout)
    assert key in document


def test_validate_json_for_a_bad_config_says_why(write_config):
    from ilctrack.paper.configs import paper_config

    data = paper_config("ilc_qp")
    data["controller"]["tolerance"] = -1
    result = CliRunner().invoke(app, ["validate", str(write_config(data)), "--json"])
    assert result.exit_code == 2
    document = json.loads(result.stdout)
    assert document["valid"] is False and "controller.tolerance" in document["error"]


def test_version_and_help():
    import ilctrack

    result = CliRunner().invoke(app, ["--version"])
    assert result.exit_code == 0 and result.stdout.strip() == f"ilctrack {ilctrack.__version__}"
    assert "--install-completion" in CliRunner().invoke(app, ["--help"]).output


def test_importing_ilctrack_sets_no_backend_and_imports_little():
    code = (
        "import sys, matplotlib\nmatplotlib.use('svg')\nimport ilctrack, ilctrack.plots.runs\n"
        "assert matplotlib.get_backend() == 'svg'\n"
        "import ilctrack.cli.app\nassert 'cvxpy' not in sys.modules, 'cvxpy imported at start'\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


def test_a_learning_run_that_leaves_its_limits_warns(tmp_path, write_config):
    from ilctrack.paper.configs import paper_config

    data = paper_config("ilc_qp")
    data["input_limits"] = [-0.5, 0.5]  # collocation stays inside; ILC-QP does not
    data["controller"]["init"] = "zeros"
    result = CliRunner().invoke(
        app, ["run", str(write_config(data)), "-q", "--results-dir", str(tmp_path / "r")]
    )
    assert result.exit_code == 0, result.output
    warning = [x for x in result.output.splitlines() if x.startswith("warning:")]
    assert len(warning) == 1 and "input_limits [-0.5, 0.5]" in warning[0], result.output
    # MPC enforces them: no warning
    data = paper_config("mpc")
    data["input_limits"] = [-0.5, 0.5]
    data["controller"]["iterations"] = 1
    result = CliRunner().invoke(
        app, ["run", str(write_config(data)), "-q", "--results-dir", str(tmp_path / "r")]
    )
    assert "warning:" not in result.output


def test_no_submodule_hides_a_public_function():
    """Importing every submodule (as a test run or a plugin may) leaves ilctrack.compare,
    run, laws and check_contraction the API's functions (a submodule named like one would
    replace the package attribute on import)."""
    import importlib
    import inspect
    import pkgutil

    import ilctrack

    for module in pkgutil.walk_packages(ilctrack.__path__, "ilctrack."):
        if module.name != "ilctrack.__main__":
            importlib.import_module(module.name)
    for name in ("compare", "run", "laws", "check_contraction", "load_config"):
        assert inspect.isfunction(getattr(ilctrack, name)), name
