"""Result folders: distinct names under concurrency, nothing that looks complete after a
kill or Ctrl-C, byte-identical metrics for identical runs, and ``run --check``.

The signal tests run the real program in subprocesses (the console script and
``python -m ilctrack``), send SIGINT or SIGKILL at fixed delays or as soon as the
hidden ``.partial`` folder appears (the writing phase), and then inspect the results folder.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.config.load import validate
from ilctrack.experiment.runner import run_experiment
from ilctrack.paper.configs import paper_config
from ilctrack.results import provenance
from ilctrack.results import run_folder as results
from ilctrack.results.run_folder import (
    INCOMPLETE,
    RUN_FILES,
    VOLATILE_KEYS,
    AtomicFolder,
    git_commit,
    write_run,
)

SCRIPT = Path(sys.executable).parent / "ilctrack"
PROGRAMS = {"script": [str(SCRIPT)], "module": [sys.executable, "-m", "ilctrack"]}


def program(how: str = "script") -> list[str]:
    if how == "script" and not SCRIPT.exists():
        how = "module"
    return PROGRAMS[how]


@pytest.fixture
def sigint_not_ignored():
    """A shell without job control starts background jobs with SIGINT ignored, and children
    inherit an ignored signal (a handled one is reset to the default by exec). Make sure
    the programs started here can be interrupted."""
    before = signal.getsignal(signal.SIGINT)
    if before == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    if before == signal.SIG_IGN:
        signal.signal(signal.SIGINT, before)


def start(args: list[str], cwd: Path, how: str = "script") -> subprocess.Popen:
    return subprocess.Popen(
        [*program(how), *args], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def make_config(kind: str):
    return validate(paper_config(kind), f"paper setup ({kind})")


def config_file(tmp_path: Path, kind: str) -> Path:
    path = tmp_path / f"{kind}.yaml"
    data = paper_config(kind)
    if kind == "mpc":  # the slow run of the scenarios below: cvxpy's 1.6 ms a step
        data["controller"]["backend"] = "cvxpy"
    path.write_text(yaml.safe_dump(data))
    return path


def inspect(results_dir: Path) -> tuple[list[Path], list[Path]]:
    """Assert what a results folder may hold after anything at all happened to the runs
    writing it; return (complete folders, leftovers marked incomplete)."""
    complete, leftovers = [], []
    if not results_dir.exists():
        return complete, leftovers
    for entry in sorted(results_dir.iterdir()):
        if entry.name.startswith("."):
            assert entry.is_dir() and entry.name.endswith(".partial"), entry
            assert results.is_incomplete(entry)
            # the marker is written right after the mkdir and removed right before the
            # rename: only those two instants leave a .partial without it
            inside = {p.name for p in entry.iterdir()}
            assert INCOMPLETE in inside or not inside or inside == set(RUN_FILES), inside
            leftovers.append(entry)
            continue
        assert entry.is_dir(), entry
        names = {p.name for p in entry.iterdir()}
        assert set(RUN_FILES) <= names, (entry, names)
        assert INCOMPLETE not in names
        metrics = json.loads((entry / "metrics.json").read_text())
        assert metrics["status"] and metrics["config_hash"]
        with np.load(entry / "trials.npz") as trials:
            assert trials["u"].ndim == 3
        complete.append(entry)
    return complete, leftovers


def without_volatile_lines(text: str) -> list[str]:
    keys = tuple(f'"{k}":' for k in VOLATILE_KEYS)
    return [line for line in text.splitlines() if not line.strip().startswith(keys)]


# --- distinct folders --------------------------------------------------------------------


def test_two_write_runs_in_the_same_second_get_distinct_folders(tmp_path, monkeypatch):
    noon = dt.datetime(2024, 5, 1, 12, 0, 0).astimezone()
    monkeypatch.setattr(results, "_now", lambda: noon)
    result = run_experiment(make_config("dc"))
    first = write_run(result, tmp_path)
    second = write_run(result, tmp_path)
    assert first.name == "20240501-120000-dc" and second.name == "20240501-120000-dc-2"
    complete, leftovers = inspect(tmp_path)
    assert complete == [first, second] and not leftovers
    assert json.loads((first / "metrics.json").read_text())["created"] == noon.isoformat()


def test_claiming_a_name_is_atomic_between_threads(tmp_path):
    """Twelve writers claim a name for the same second at once: all distinct."""
    noon = dt.datetime(2024, 5, 1, 12, 0, 0)
    barrier = threading.Barrier(12)

    def claim(i: int) -> Path:
        folder = AtomicFolder(tmp_path, "x", noon)
        barrier.wait()
        with folder as tmp:
            (tmp / "i").write_text(str(i))
        return folder.final

    with ThreadPoolExecutor(12) as pool:
        finals = list(pool.map(claim, range(12)))
    assert len(set(finals)) == 12
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in finals)
    assert sorted(int((p / "i").read_text()) for p in finals) == list(range(12))


def test_a_partial_folder_of_a_killed_run_is_skipped_not_reused(tmp_path):
    noon = dt.datetime(2024, 5, 1, 12, 0, 0)
    (tmp_path / ".20240501-120000-x.partial").mkdir()  # what a SIGKILL leaves
    with (folder := AtomicFolder(tmp_path, "x", noon)) as tmp:
        assert (tmp / INCOMPLETE).exists()
    assert folder.final.name == "20240501-120000-x-2" and not (folder.final / INCOMPLETE).exists()


def test_an_exception_while_writing_removes_the_partial_folder(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with AtomicFolder(tmp_path, "x") as tmp:
            (tmp / "metrics.json").write_text("{}")
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_concurrent_processes_get_distinct_complete_identical_folders(tmp_path, sigint_not_ignored):
    """Three `ilctrack run` of one config at once: three folders (usually in the same
    second, so -2 and -3), each complete, and equal byte for byte apart from timings."""
    config = config_file(tmp_path, "dc")
    runs = [
        start(["run", str(config), "--results-dir", "res", "-q"], tmp_path, how)
        for how in ("script", "script", "module")
    ]
    for proc in runs:
        _, stderr = proc.communicate(timeout=120)
        assert proc.returncode == 0, stderr
    complete, leftovers = inspect(tmp_path / "res")
    assert len(complete) == 3 and not leftovers
    first, *others = complete
    for other in others:
        for name in RUN_FILES:
            a, b = (first / name).read_bytes(), (other / name).read_bytes()
            if name == "metrics.json":
                assert without_volatile_lines(a.decode()) == without_volatile_lines(b.decode())
            else:
                assert a == b, name


# --- Ctrl-C and kill -9 ------------------------------------------------------------------


def _wait_for_partial(results_dir: Path, proc: subprocess.Popen, timeout: float = 60) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if results_dir.exists() and any(p.name.endswith(".partial") for p in results_dir.iterdir()):
            return True
        time.sleep(0.002)
    return False


# (signal, config, when): a delay in seconds after the start, or "writing+D": D seconds
# after the partial folder appeared. mpc takes ~2 s to run, dc ~0.05 s; with the ~0.7 s of
# imports and ~0.7 s of plotting, 0.2 s falls in the imports and 0.8-1.5 s in the run.
SCENARIOS = [
    ("SIGINT", "mpc", 0.2),
    ("SIGINT", "mpc", 0.8),
    ("SIGINT", "mpc", 1.5),
    ("SIGINT", "dc", "writing+0"),
    ("SIGINT", "dc", "writing+0.2"),
    ("SIGINT", "dc", "writing+0.6"),
    ("SIGKILL", "mpc", 0.8),
    ("SIGKILL", "mpc", 1.5),
    ("SIGKILL", "dc", "writing+0"),
    ("SIGKILL", "dc", "writing+0.1"),
    ("SIGKILL", "dc", "writing+0.3"),
    ("SIGKILL", "dc", "writing+0.6"),
]


def _scenario(tmp_path: Path, i: int, signame: str, kind: str, when) -> dict:
    results_dir = tmp_path / f"res{i}"
    args = ["run", str(config_file(tmp_path, kind)), "--results-dir", str(results_dir)]
    if i % 2:
        args.append("-q")  # and the others with the progress bar on
    proc = start(args, tmp_path, "module" if i % 3 == 1 else "script")
    hit_writing = None
    if isinstance(when, str):
        hit_writing = _wait_for_partial(results_dir, proc)
        time.sleep(float(when.split("+")[1]))
    else:
        time.sleep(when)
    proc.send_signal(getattr(signal, signame))
    stdout, stderr = proc.communicate(timeout=120)
    return {
        "rc": proc.returncode,
        "stdout": stdout,
        "stderr": stderr,
        "dir": results_dir,
        "writing": hit_writing,
    }


def test_sigint_and_sigkill_never_leave_a_folder_that_looks_complete(tmp_path, sigint_not_ignored):
    with ThreadPoolExecutor(len(SCENARIOS)) as pool:
        outcomes = list(
            pool.map(lambda a: _scenario(tmp_path, *a), [(i, *s) for i, s in enumerate(SCENARIOS)])
        )
    for (signame, kind, when), got in zip(SCENARIOS, outcomes, strict=True):
        where = f"{signame} {kind} at {when}: rc {got['rc']}, stderr {got['stderr'][-300:]!r}"
        complete, leftovers = inspect(got["dir"])
        if "Traceback" in got["stderr"] and not re.search(r'File "[^"]*/ilctrack/', got["stderr"]):
            # On a loaded machine the signal can fall in Python's own start-up (site.py,
            # finding the package) before ilctrack.__main__ runs, or in importlib's lock
            # callback, which prints "Exception ignored" and drops the interrupt (seen):
            # no frame of the package. Then nothing was written, or, when Python dropped
            # the interrupt, the run went on to one complete folder.
            assert not leftovers and len(complete) <= 1, where
            continue
        assert "Traceback" not in got["stderr"], where
        finished = "written:" in got["stdout"] or "the result was written" in got["stderr"]
        if signame == "SIGINT" and finished:
            # It came after the result was renamed into place: exit 130 with a message
            # saying so, 0 if the program was already done, or -2 while Python shut down
            # (by then Python has put back the default action of SIGINT).
            assert got["rc"] in (0, 130, -signal.SIGINT), where
            assert isinstance(when, str) and len(complete) == 1 and not leftovers, where
        elif signame == "SIGINT":
            # 130, or death by SIGINT itself, which a shell reports as 130 too (seen once
            # in six runs with the MPC solver busy: the line was printed, nothing written)
            assert got["rc"] in (130, -signal.SIGINT), where
            assert "interrupted: no result written" in got["stderr"], where
            assert not complete and not leftovers, where  # the partial folder is removed
        else:
            assert got["rc"] in (-signal.SIGKILL, 0), where
            assert len(complete) + len(leftovers) <= 1, where
            if when == "writing+0":  # plotting alone takes longer than this
                assert got["writing"] and len(leftovers) == 1, where
                # killed between the mkdir and the marker, the .partial is still empty
                partial = leftovers[0]
                assert (partial / INCOMPLETE).exists() or not any(partial.iterdir()), where
            if not isinstance(when, str):
                assert not complete and not leftovers, where  # killed before writing


def test_ctrl_c_hidden_by_a_failing_clean_up_still_exits_130(tmp_path, monkeypatch):
    """numpy's savez closes its zip in a ``finally``, which raises ValueError when Ctrl-C
    came mid-member; the CLI must still see an interrupt (found by the test above)."""

    def savez_interrupted(*args, **kwargs):
        try:
            raise KeyboardInterrupt
        finally:
            raise ValueError("Can't close the ZIP file while there is an open writing handle")

    # trials.npz is stored by default (np.savez), deflated with --compress
    monkeypatch.setattr(results.np, "savez", savez_interrupted)
    monkeypatch.setattr(results.np, "savez_compressed", savez_interrupted)
    config = config_file(tmp_path, "dc")
    result = CliRunner().invoke(app, ["run", str(config), "--results-dir", str(tmp_path / "r")])
    assert result.exit_code == 130, result.output
    # off a terminal, progress lines come first; the last line says what happened
    assert result.output.strip().splitlines()[-1] == "interrupted: no result written"
    assert "Traceback" not in result.output
    assert list((tmp_path / "r").iterdir()) == []


def test_ctrl_c_in_compare_exits_130_and_writes_nothing(tmp_path, monkeypatch):
    def plot_interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("ilctrack.plots.runs.plot_compare", plot_interrupted)
    config = config_file(tmp_path, "dc")
    args = ["compare", str(config), "--results-dir", str(tmp_path / "r")]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 130 and "interrupted: no result written" in result.output
    assert list((tmp_path / "r").iterdir()) == []  # nor the runs written inside it


# --- reproducibility ----------------------------------------------------------------------


def test_identical_runs_give_identical_metrics_apart_from_timings(tmp_path):
    cfg = make_config("ilc_qp")
    first = write_run(run_experiment(cfg), tmp_path)
    second = write_run(run_experiment(cfg), tmp_path)
    a, b = ((f / "metrics.json").read_text() for f in (first, second))
    assert without_volatile_lines(a) == without_volatile_lines(b)
    metrics = json.loads(a)
    assert list(metrics)[-len(VOLATILE_KEYS) :] == list(VOLATILE_KEYS)  # last: easy to cut
    assert dt.datetime.fromisoformat(metrics["created"]).tzinfo is not None
    assert metrics["wall_time_s"] > 0
    assert re.fullmatch(r"[0-9a-f]{64}", metrics["config_hash"])
    assert {"python", "ilctrack", "numpy", "scipy", "cvxpy"} <= set(metrics["versions"])
    for name in ("config.yaml", "trials.npz"):
        assert (first / name).read_bytes() == (second / name).read_bytes(), name


def test_git_commit_is_a_hash_or_none_and_prints_nothing(capfd, monkeypatch, tmp_path):
    commit = git_commit()
    assert commit is None or re.fullmatch(r"[0-9a-f]{40}", commit)
    # imported from a folder that is no git checkout (git fails there): None, silently
    elsewhere = tmp_path / "ilctrack"
    elsewhere.mkdir()
    monkeypatch.setattr(provenance, "__file__", str(elsewhere / "provenance.py"))
    assert git_commit() is None and provenance.git_dirty(git_commit()) is None
    assert capfd.readouterr() == ("", "")


# --- run --check --------------------------------------------------------------------------

cli = CliRunner()


def check(folder: Path, *extra: str):
    return cli.invoke(app, ["run", "--check", str(folder), "-q", *extra])


def edit_metrics(folder: Path, change) -> None:
    path = folder / "metrics.json"
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data, indent=2))


@pytest.fixture
def fresh_folder(tmp_path):
    return write_run(run_experiment(make_config("ilc_qp")), tmp_path / "res")


def test_check_of_a_fresh_folder_passes_and_writes_nothing(fresh_folder, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    before = sorted(tmp_path.rglob("*"))
    result = check(fresh_folder)
    assert result.exit_code == 0, result.output
    assert "identical within tolerance" in result.output and "rtol = 1e-09" in result.output
    assert sorted(tmp_path.rglob("*")) == before


def test_check_names_a_changed_metric_and_fails(fresh_folder):
    edit_metrics(
        fresh_folder, lambda m: m["error_history"].__setitem__(1, m["error_history"][1] * 1.01)
    )
    result = check(fresh_folder)
    assert result.exit_code == 1, result.output
    line = next(x for x in result.output.splitlines() if x.startswith("DIFFERENT"))
    assert "error_history[1]" in line and "rel. diff 9.90e-03" in line
    assert "different: 1 value(s)" in result.output


def test_check_tolerance_is_relative_and_printed(fresh_folder):
    edit_metrics(
        fresh_folder, lambda m: m.__setitem__("final_error", m["final_error"] * (1 + 1e-11))
    )
    assert check(fresh_folder).exit_code == 0
    result = check(fresh_folder, "--rtol", "1e-13", "--atol", "0")
    assert result.exit_code == 1 and "final_error" in result.output
    assert "rtol = 1e-13, atol = 0" in result.output


def test_check_compares_the_trial_arrays(fresh_folder):
    with np.load(fresh_folder / "trials.npz") as data:
        arrays = dict(data)
    arrays["y"][2, 40, 1] += 1e-3
    np.savez_compressed(fresh_folder / "trials.npz", **arrays)
    result = check(fresh_folder)
    assert result.exit_code == 1, result.output
    assert "trials.npz:y[2,40,1]" in result.output and "1 of 800 values differ" in result.output


def test_check_reports_other_code_as_information_only(fresh_folder):
    def other_code(m):
        m["git_commit"] = "0" * 40
        m["versions"]["numpy"] = "1.0.0"
        m["wall_time_s"], m["created"] = 99.0, "2000-01-01T00:00:00+00:00"

    edit_metrics(fresh_folder, other_code)
    result = check(fresh_folder)
    assert result.exit_code == 0, result.output
    assert "info: git_commit: recorded" in result.output
    assert 'info: versions.numpy: recorded "1.0.0"' in result.output
    assert "wall_time_s" not in result.output.split("\n", 1)[1]


def test_check_of_something_else_exits_2(fresh_folder, tmp_path):
    copied = tmp_path / "copied"  # a partial folder someone copied under a plain name
    shutil.copytree(fresh_folder, copied)
    (copied / INCOMPLETE).write_text("")
    partial = fresh_folder.parent / f".{fresh_folder.name}.partial"
    os.rename(fresh_folder, partial)
    (tmp_path / "empty").mkdir()
    cases = {
        copied: "an incomplete result folder",
        tmp_path / "empty": "not a result folder (no config.yaml, metrics.json, trials.npz)",
        tmp_path / "nope": "no such folder",
        partial: "an incomplete result folder",
    }
    for folder, message in cases.items():
        result = check(folder)
        assert result.exit_code == 2, (folder, result.output)
        assert result.output.startswith(f"error: {folder}: ") and message in result.output
        assert len(result.output.strip().splitlines()) == 1 and "Traceback" not in result.output
    result = cli.invoke(app, ["run", str(tmp_path / "x.yaml"), "--check", str(partial)])
    assert result.exit_code == 2 and "no CONFIG" in result.output
