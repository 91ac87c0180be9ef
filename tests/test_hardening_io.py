"""Errors while writing results, figure outputs, Ctrl-C at the edges (issue: hardening,
second round). Every failure is one line, a non-zero exit, and no folder that looks
complete; where the computation finished, the message says where it was kept."""

import datetime as dt
import errno
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.paper.configs import paper_config
from ilctrack.results import folders
from ilctrack.results.folders import AtomicFolder, sigint_held

runner = CliRunner()


def lines_of(result) -> list[str]:
    return result.output.strip().splitlines()


def one_error(result, code: int) -> str:
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    errors = [x for x in lines_of(result) if x.startswith("error:")]
    assert len(errors) == 1, result.output
    return errors[0]


def complete_folders(results: Path) -> list[Path]:
    if not results.exists():
        return []
    return [p for p in results.iterdir() if not p.name.startswith(".")]


@pytest.mark.parametrize(
    "name,out,expected",
    [
        ("fig3", "somefolder", "fig3 is written as .png or .svg or .pdf, got no suffix"),
        ("fig5", "x.txt", "got '.txt'"),
        ("table1", "table.json", "table1 is written as .md, got '.json'"),
    ],
)
def test_figure_out_must_have_a_format_and_never_overwrites_its_own_outputs(
    tmp_path, write_config, name, out, expected
):
    kinds = {"fig3": "dc", "fig5": "ilc_qp", "table1": "mpc"}
    config = write_config(paper_config(kinds[name]))
    result = runner.invoke(app, ["figure", name, str(config), "--out", str(tmp_path / out)])
    assert expected in one_error(result, 2)
    assert list(tmp_path.glob(Path(out).stem + "*")) == []


def test_figure_out_under_a_file_is_one_line(tmp_path, write_config):
    (tmp_path / "afile").write_text("x")
    config = write_config(paper_config("dc"))
    out = tmp_path / "afile" / "fig.png"
    result = runner.invoke(app, ["figure", "fig3", str(config), "--out", str(out), "-q"])
    assert "a part of the path is a file, not a folder" in one_error(result, 1)


def test_an_empty_results_dir_is_refused(write_config, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    config = write_config(paper_config("dc"))
    result = runner.invoke(app, ["run", str(config), "--results-dir", "", "-q"])
    assert result.exit_code == 2 and "must name a folder" in result.output
    assert [p.name for p in tmp_path.iterdir()] == [config.name]


def test_a_disk_full_while_writing_keeps_the_computation_elsewhere(
    tmp_path, write_config, monkeypatch
):
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", "trajectory.png")

    monkeypatch.setattr("ilctrack.plots.runs.save_run_figures", full)
    config = write_config(paper_config("ilc_qp"))
    results = tmp_path / "results"
    result = runner.invoke(app, ["run", str(config), "--results-dir", str(results), "-q"])
    line = one_error(result, 1)
    assert "No space left on device" in line and "ilc_qp converged after 4 trials" in line
    assert complete_folders(results) == []
    kept = Path(line.split("were saved to ")[1].split()[0])
    assert {p.name for p in (kept / "0-ilc_qp").iterdir()} == {
        "config.yaml",
        "metrics.json",
        "trials.npz",
    }


def test_a_dangling_symlink_at_the_final_name_is_passed_over(tmp_path):
    now = dt.datetime(2026, 1, 2, 3, 4, 5).astimezone()
    (tmp_path / "20260102-030405-run").symlink_to(tmp_path / "nowhere")
    folder = AtomicFolder(tmp_path, "run", now)
    with folder as tmp:
        (tmp / "a").write_text("x")
    assert folder.final.name == "20260102-030405-run-2" and folder.state == "published"
    assert (folder.final / "a").read_text() == "x"


def test_stdout_on_a_full_disk_is_one_line_and_says_the_result_was_written(tmp_path, write_config):
    config = write_config(paper_config("dc"))
    results = tmp_path / "r"
    with open("/dev/full", "w") as full:
        done = subprocess.run(
            [sys.executable, "-m", "ilctrack", "run", str(config), "--results-dir", str(results)],
            stdout=full,
            stderr=subprocess.PIPE,
            text=True,
            timeout=120,
        )
    assert done.returncode == 1, done.stderr
    assert "Traceback" not in done.stderr and "Exception ignored" not in done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("error: cannot write to standard output: No space left on device")
    (written,) = complete_folders(results)
    assert f"the result was written: {written}" in last


def test_sigint_is_held_while_a_folder_is_published():
    # A Ctrl-C during the rename waits until the folder is settled, then arrives.
    settled = False
    with pytest.raises(KeyboardInterrupt):
        with sigint_held():
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):  # give the signal every chance to land here
                sum(range(100))
            settled = True  # reached: the signal did not cut the block
        raise AssertionError("the held Ctrl-C should arrive when the block ends")
    assert settled
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_the_interrupt_message_matches_what_is_on_disk(tmp_path, write_config, monkeypatch):
    config = write_config(paper_config("dc"))
    results = tmp_path / "r"
    from ilctrack.cli import run as cli

    # Ctrl-C while printing the summary: the folder is published, and the message says so
    real = cli._summary

    def interrupted_summary(result):
        real(result)
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_summary", interrupted_summary)
    result = runner.invoke(app, ["run", str(config), "--results-dir", str(results)])
    assert result.exit_code == 130
    (written,) = complete_folders(results)
    assert lines_of(result)[-1] == f"interrupted: the result was written: {written}"
    monkeypatch.undo()

    # Ctrl-C while the folder is being written: nothing is left, and the message says so
    def interrupted_plots(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("ilctrack.plots.runs.save_run_figures", interrupted_plots)
    other = tmp_path / "r2"
    result = runner.invoke(app, ["run", str(config), "--results-dir", str(other)])
    assert result.exit_code == 130
    assert lines_of(result)[-1] == "interrupted: no result written"
    assert list(other.iterdir()) == []
    # and a later command in the same process does not inherit the last folder
    assert folders.last_folder() is None or folders.last_folder().state != "published"


def test_a_name_too_long_for_a_folder_is_refused_before_the_run(write_config, tmp_path):
    data = paper_config("dc")
    data["name"] = "n" * 201
    result = runner.invoke(app, ["run", str(write_config(data)), "--results-dir", str(tmp_path)])
    assert "name: string should have at most 200 characters" in one_error(result, 2)
    data["name"] = "n" * 200  # the longest: its folder can be written
    result = runner.invoke(
        app, ["run", str(write_config(data)), "--results-dir", str(tmp_path / "r"), "-q"]
    )
    assert result.exit_code == 0, result.output
    (folder,) = complete_folders(tmp_path / "r")
    assert folder.name.endswith("n" * 200)


def test_work_a_valid_config_implies_is_bounded_and_stated(write_config):
    # collocation over 10^5 samples (600,000 variables) is refused before it is built
    data = paper_config("dc")
    data["dt"] = 1e-4
    result = runner.invoke(app, ["validate", str(write_config(data))])
    assert "duration: direct collocation over N = 100000 samples has 600000 variables" in (
        one_error(result, 2)
    )
    # a long run keeps only its first and last trials' arrays (every error norm), and says so
    data = paper_config("ilc_mf")
    data.update(dt=1e-5, duration=10.0)
    data["controller"]["init"] = "zeros"
    result = runner.invoke(app, ["validate", str(write_config(data)), "--json"])
    report = json.loads(result.stdout)
    assert report["history_bytes"] == 2 * 2 * 1_000_000 * 4 * 8
    assert report["keeps_every_trial"] is False
    # and validate says what an accepted one costs
    result = runner.invoke(app, ["validate", str(write_config(paper_config("ilc_qp"))), "--json"])
    assert json.loads(result.stdout)["history_bytes"] == 2 * 51 * 100 * 4 * 8


def test_a_ctrl_c_during_a_config_dump_is_delivered_after_it(monkeypatch):
    """Raised inside pydantic's serializer (a union's discriminator) a KeyboardInterrupt
    becomes a warning and is lost; config_dump holds it back and raises it once the dump
    is whole (the flaky SIGINT test that exited 0 mid-write)."""
    import signal

    from ilctrack.config.experiment import ExperimentConfig
    from ilctrack.results.metrics import config_dump
    from tests.conftest import make_config

    cfg = make_config("mpc")
    done = []
    original = ExperimentConfig.model_dump

    def interrupted(self, **kwargs):
        signal.raise_signal(signal.SIGINT)  # Ctrl-C in the middle of the dump
        out = original(self, **kwargs)
        done.append(out)
        return out

    monkeypatch.setattr(ExperimentConfig, "model_dump", interrupted)
    with pytest.raises(KeyboardInterrupt):
        config_dump(cfg)
    assert done and done[0]["controller"]["kind"] == "mpc"
