"""Sessions that can be moved and trusted (issue 20 item 1, issue 22 items 3, 4, 11, 13),
through the real CLI, with examples/simulated_machine.py (numpy and scipy only) as the
machine: a session moved and renamed mid-way ends with the history of one left in place; a
tampered or malformed session is one line naming the file and the problem; two steps at once
accept one answer; an init cut short leaves nothing that looks like a session."""

import importlib.util
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.config.load import load_config
from ilctrack.experiment.runner import run_experiment

ROOT = Path(__file__).resolve().parent.parent
runner = CliRunner()

_spec = importlib.util.spec_from_file_location("machine", ROOT / "examples/simulated_machine.py")
machine = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(machine)


def cli(*args) -> dict:
    result = runner.invoke(app, [*map(str, args), "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def error_line(*args, code: int = 2) -> str:
    result = runner.invoke(app, list(map(str, args)))
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    (line,) = result.output.strip().splitlines()
    assert line.startswith("error: ")
    return line


def files_config(tmp_path: Path) -> Path:
    """A config naming two files: a csv reference (a figure eight, ';' separated) and
    disturbance samples, each in its own folder, with paths relative to the config."""
    tmp_path.mkdir(exist_ok=True)
    N, dt = 60, 0.05
    t = dt * np.arange(1, N + 1)
    theta = 2 * np.pi * t / (N * dt)
    (tmp_path / "refs").mkdir()
    (tmp_path / "refs" / "eight.csv").write_text(
        "# a figure eight\nt;x;y\n"
        + "".join(
            f"{a!r};{math.sin(b)!r};{math.sin(2 * b) / 2!r}\n"
            for a, b in zip(t.tolist(), theta.tolist(), strict=True)
        )
    )
    (tmp_path / "dist").mkdir()
    np.savetxt(tmp_path / "dist" / "eight.csv", 0.01 * np.ones((N, 2)), delimiter=",")
    data = yaml.safe_load((ROOT / "configs/ilc_qp.yaml").read_text())
    data.update(
        name="portable",
        input_limits=None,
        dt=dt,
        duration=N * dt,
        reference={"kind": "csv", "path": "refs/eight.csv"},
        disturbance={"repeating": {"at": "input", "kind": "samples", "file": "dist/eight.csv"}},
    )
    data["plant"]["A"] = [[0, 0.7, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0.7], [0, 0, 0, 0]]
    data["controller"].update(init="zeros", max_iterations=6)
    data.pop("collocation", None)
    config = tmp_path / "machine.yaml"
    config.write_text(yaml.safe_dump(data))
    return config


def step(session: Path, issued: dict, work: Path, k: int) -> dict:
    measured = work / f"answer-{k}.csv"
    machine.answer(session / "config.yaml", session / Path(issued["next"]).name, measured)
    return cli("learn", "step", session, "--measured", measured)


@pytest.mark.slow
def test_a_session_moved_and_renamed_mid_way_ends_with_the_same_history(tmp_path):
    config = files_config(tmp_path / "here")
    still, moving = tmp_path / "still", tmp_path / "lab" / "monday"
    issued = {s: cli("learn", "init", config, "--session", s) for s in (still, moving)}
    copied = yaml.safe_load((moving / "config.yaml").read_text())
    assert copied["reference"]["path"] == "files/eight.csv"
    assert copied["disturbance"]["repeating"]["file"].startswith("files/")
    errors = {still: [], moving: []}
    for k in range(20):
        if k == 2:  # the originals go, the session moves to another folder under a new name
            shutil.rmtree(tmp_path / "here" / "refs")
            shutil.rmtree(tmp_path / "here" / "dist")
            moved = tmp_path / "elsewhere" / "tuesday"
            moved.parent.mkdir()
            shutil.move(moving, moved)
            errors[moved] = errors.pop(moving)
            issued[moved] = issued.pop(moving)
            moving = moved
        for s in (still, moving):
            issued[s] = step(s, issued[s], tmp_path, k)
            errors[s].append(issued[s]["error"])
        if issued[still]["next"] is None:
            break
    assert issued[moving]["next"] is None and len(errors[moving]) > 3
    assert errors[still] == errors[moving]  # bit for bit
    status = cli("learn", "status", moving)
    assert status["errors"] == errors[moving] and status["status"] == issued[still]["status"]
    # and the history is the one `ilctrack run` computes for the same plant (the stand-in
    # machine applies no disturbance: the run is told so)
    data = yaml.safe_load((moving / "config.yaml").read_text())
    del data["disturbance"]
    (moving / "nodist.yaml").write_text(yaml.safe_dump(data))
    expected = run_experiment(load_config(moving / "nodist.yaml"))
    np.testing.assert_allclose(errors[moving], expected.error_history, rtol=1e-9)
    assert status["status"] == expected.status.value


@pytest.fixture
def session(tmp_path):
    folder = tmp_path / "s"
    issued = cli("learn", "init", ROOT / "configs/ilc_qp.yaml", "--session", folder)
    issued = step(folder, issued, tmp_path, 0)  # one trial in: errors, a state-001, ...
    measured = tmp_path / "answer-1.csv"
    machine.answer(folder / "config.yaml", Path(issued["next"]), measured)
    return folder, measured


def _meta(folder: Path, change) -> None:
    path = folder / "session.json"
    meta = json.loads(path.read_text())
    change(meta)
    path.write_text(json.dumps(meta))


TAMPERED = {
    "errors edited": (
        lambda f: _meta(f, lambda m: m["errors"].__setitem__(0, 0.001)),
        "session.json: edited by hand",
    ),
    "law swapped in config.yaml": (
        lambda f: (f / "config.yaml").write_text(
            (f / "config.yaml").read_text().replace("kind: ilc_qp", "kind: ilc_lqr")
        ),
        "config.yaml: changed since the session wrote it",
    ),
    "loop file truncated": (
        lambda f: os.truncate(f / "loop-001.npz", 10),
        "loop-001.npz: changed since the session wrote it",
    ),
    "loop file empty": (
        lambda f: (f / "loop-001.npz").write_bytes(b""),
        "loop-001.npz: changed since the session wrote it",
    ),
    "loop file pickled": (
        lambda f: np.save(open(f / "loop-001.npz", "wb"), np.array([{"u": 1}]), allow_pickle=True),
        "loop-001.npz: changed since the session wrote it",
    ),
    "loop file a 0-d array": (
        lambda f: np.savez(f / "loop-001.npz", **{"value:u": np.float64(3.0)}),
        "loop-001.npz: changed since the session wrote it",
    ),
    "loop file removed": (
        lambda f: (f / "loop-001.npz").unlink(),
        "loop-001.npz: missing; the session relies on it",
    ),
    "issued input edited": (
        lambda f: (f / "input-001.csv").write_text(
            (f / "input-001.csv").read_text().replace("0.", "0.9", 1)
        ),
        "input-001.csv: changed since the session wrote it",
    ),
    "pending missing": (lambda f: _meta(f, lambda m: m.pop("pending")), "pending: missing"),
    "pending null (as if ended)": (
        lambda f: _meta(f, lambda m: m.__setitem__("pending", None)),
        "session.json: edited by hand",
    ),
    "pending a list": (
        lambda f: _meta(f, lambda m: m.__setitem__("pending", [])),
        "pending: must be an object (the file issued last) or null, got []",
    ),
    "step not an integer": (
        lambda f: _meta(f, lambda m: m.__setitem__("step", 1.5)),
        "step: must be an integer, got 1.5",
    ),
    "step a string": (
        lambda f: _meta(f, lambda m: m.__setitem__("step", "1")),
        "step: must be an integer",
    ),
    "status swapped to converged": (
        lambda f: _meta(f, lambda m: m.__setitem__("status", "converged")),
        "session.json: edited by hand",
    ),
    "escape sequence in the law": (
        lambda f: _meta(f, lambda m: m.__setitem__("law", "ilc_qp\x1b[2J")),
        "session.json: edited by hand",
    ),
    "errors a string": (
        lambda f: _meta(f, lambda m: m.__setitem__("errors", "x")),
        'errors: must be a list of numbers, got "x"',
    ),
    "an error not a number": (
        lambda f: _meta(f, lambda m: m["errors"].__setitem__(0, "x")),
        "errors.0: must be a number",
    ),
    "loop file outside the session": (
        lambda f: _meta(f, lambda m: m.__setitem__("loop", "../elsewhere.npz")),
        "loop: '../elsewhere.npz' is not a file of the session",
    ),
    "files missing": (lambda f: _meta(f, lambda m: m.pop("files")), "files: missing"),
    "not JSON": (lambda f: (f / "session.json").write_text("{"), "session.json: not JSON"),
    "nested too deeply": (
        lambda f: (f / "session.json").write_text("[" * 100_000),
        "session.json: not a session file (nested too deeply)",
    ),
    "a list": (lambda f: (f / "session.json").write_text("[]"), "not a session file of format"),
    "binary": (
        lambda f: (f / "session.json").write_bytes(b"\x00\xff\xfe"),
        "session.json: not UTF-8 text",
    ),
    "the loop file a FIFO": (
        lambda f: ((f / "loop-001.npz").unlink(), os.mkfifo(f / "loop-001.npz")),
        "loop-001.npz: not a regular file",
    ),
    "a FIFO": (
        lambda f: ((f / "session.json").unlink(), os.mkfifo(f / "session.json")),
        "session.json: not a regular file",
    ),
}


@pytest.mark.parametrize("tamper", list(TAMPERED))
def test_a_tampered_or_malformed_session_is_one_line_and_changes_nothing(session, tamper):
    folder, measured = session
    change, expected = TAMPERED[tamper]
    change(folder)
    before = sorted(p.name for p in folder.iterdir())
    for command in (("learn", "step", folder, "--measured", measured), ("learn", "status", folder)):
        line = error_line(*command)
        assert expected in line, line
    assert sorted(p.name for p in folder.iterdir()) == before


def test_status_checks_every_measured_copy(session):
    folder, _ = session
    copy = folder / "measured-000.csv"
    copy.write_text(copy.read_text().replace("0.1,", "0.1,9", 1))
    assert "measured-000.csv: changed since the session wrote it" in error_line(
        "learn", "status", folder
    )


def test_a_step_while_another_holds_the_session_is_refused(session):
    from ilctrack.sessions import guard

    folder, measured = session
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    with guard.locked(folder):
        line = error_line("learn", "step", folder, "--measured", measured)
    assert "another `learn step` is running on this session" in line
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    assert cli("learn", "step", folder, "--measured", measured)["error"] > 0  # lock released


@pytest.mark.slow
def test_two_steps_at_once_accept_exactly_one_answer(session, tmp_path):
    folder, measured = session
    other = tmp_path / "other.csv"  # the same trial, measured with noise: another answer
    machine.answer(folder / "config.yaml", folder / "input-001.csv", other, noise=1e-9)
    command = [sys.executable, "-m", "ilctrack"]
    steps = [
        subprocess.Popen(
            [*command, "learn", "step", str(folder), "--measured", str(m), "-q"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for m in (measured, other)
    ]
    done = [(p.wait(timeout=300), p.stderr.read()) for p in steps]
    codes = sorted(code for code, _ in done)
    assert codes == [0, 2], done
    (refusal,) = [text for code, text in done if code == 2]
    assert "another `learn step` is running" in refusal or "was already answered" in refusal, (
        refusal
    )
    assert "Traceback" not in refusal
    (winner,) = [m for m, (code, _) in zip((measured, other), done, strict=True) if code == 0]
    kept = np.loadtxt(folder / "measured-001.csv", delimiter=",", skiprows=1)[:, 1:]
    sent = np.loadtxt(winner, delimiter=",", skiprows=2)[:, 1:]
    np.testing.assert_array_equal(kept, sent)
    assert len(json.loads((folder / "session.json").read_text())["errors"]) == 2


def test_an_init_cut_short_leaves_no_session_and_can_be_run_again(tmp_path, monkeypatch):
    from ilctrack.sessions import session as sessions

    real = sessions._write_atomic

    def full_disk(path, data):
        if Path(path).name == "session.json":
            raise OSError(28, "No space left on device")
        real(path, data)

    monkeypatch.setattr(sessions, "_write_atomic", full_disk)
    folder = tmp_path / "s"
    result = runner.invoke(
        app, ["learn", "init", str(ROOT / "configs/ilc_qp.yaml"), "--session", str(folder)]
    )
    assert result.exit_code == 2 and "No space left on device" in result.output
    assert sorted(tmp_path.iterdir()) == []  # no folder, not even a hidden partial one
    monkeypatch.setattr(sessions, "_write_atomic", real)
    assert (
        "input-000.csv"
        in cli("learn", "init", ROOT / "configs/ilc_qp.yaml", "--session", folder)["next"]
    )
    # a second init into the session is refused, and leaves it as it was
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    line = error_line("learn", "init", ROOT / "configs/ilc_qp.yaml", "--session", folder)
    assert "exists and is not empty" in line
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before


def test_status_shows_no_raw_escape_sequences(tmp_path):
    folder = tmp_path / "s\x1b[2Jx"
    cli("learn", "init", ROOT / "configs/ilc_qp.yaml", "--session", folder)
    result = runner.invoke(app, ["learn", "status", str(folder)])
    assert result.exit_code == 0, result.output
    assert "\x1b" not in result.output and "\\x1b[2J" in result.output


@pytest.mark.slow
def test_a_converged_session_names_and_exports_the_input_run_ends_with(tmp_path):
    config = ROOT / "configs/ilc_qp.yaml"
    expected = run_experiment(load_config(config, ["plant.A.0.1=0.7", "plant.A.2.3=0.7"]))
    folder = tmp_path / "s"
    issued = cli("learn", "init", config, "--session", folder)
    plant = yaml.safe_load((folder / "config.yaml").read_text())
    plant["plant"]["A"][0][1] = plant["plant"]["A"][2][3] = 0.7  # the machine, not the model
    (tmp_path / "machine.yaml").write_text(yaml.safe_dump(plant))
    errors = []
    while issued["next"] is not None:
        measured = tmp_path / f"m{len(errors)}.csv"
        machine.answer(tmp_path / "machine.yaml", Path(issued["next"]), measured)
        issued = cli("learn", "step", folder, "--measured", measured)
        errors.append(issued["error"])
    np.testing.assert_allclose(errors, expected.error_history, rtol=1e-9)
    status = cli("learn", "status", folder)
    last = len(errors) - 1
    assert status["status"] == "converged" == expected.status.value and status["converged"]
    assert status["final_input"] == f"input-{last:03d}.csv" and status["final_trial"] == last
    assert status["files"]["pending"] is None
    assert status["files"]["issued"] == [f"input-{k:03d}.csv" for k in range(last + 1)]
    assert status["files"]["accepted"] == [f"measured-{k:03d}.csv" for k in range(last + 1)]
    done = cli("learn", "export", folder, "--out", tmp_path / "keep.csv")
    assert done["trial"] == last and done["status"] == "converged"
    exported = np.loadtxt(tmp_path / "keep.csv", delimiter=",", skiprows=2)
    np.testing.assert_array_equal(exported[:, 0], 0.1 * np.arange(100))  # u[k] from t = k dt
    np.testing.assert_allclose(exported[:, 1:], expected.inputs[-1], rtol=1e-9, atol=1e-12)
    assert (tmp_path / "keep.csv").read_text().splitlines()[1] == "t,a_x,a_y"
    # the figure: the last measured output, drawn against the reference
    from ilctrack.sessions import session as sessions

    cfg, meta = sessions.load(folder)
    fig = sessions.progress_figure(cfg, folder, meta)
    errors_axis, path_axis = fig.axes
    drawn = {line.get_label(): line.get_xydata() for line in path_axis.lines}
    np.testing.assert_allclose(drawn[f"trial {last}"], expected.outputs[-1], rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(drawn["reference"], expected.reference)
    assert errors_axis.get_ylabel().endswith("[m]")
    np.testing.assert_allclose(errors_axis.lines[0].get_ydata(), errors)


def test_export_before_any_trial_is_one_line(tmp_path):
    folder = tmp_path / "s"
    cli("learn", "init", ROOT / "configs/ilc_qp.yaml", "--session", folder)
    assert "no trial measured yet" in error_line("learn", "export", folder)


def logger_file(measured: Path, out: Path) -> Path:
    """The stand-in machine's answer as a data logger writes it (standard library only):
    ';' separated, comments, a marked units row, columns renamed and reordered, extra
    channels."""
    lines = measured.read_text().splitlines()
    rows = [line.split(",") for line in lines[2:]]
    text = [lines[0], "# DAQ-9 export", "# units: ;s;V;m;m", "chan0;time;supply;Y_pos;X_pos"]
    text += [f"ok;{t};24.0;{y};{x}" for t, x, y in rows]
    out.write_text("\n".join(text) + "\n")
    return out


@pytest.mark.slow
def test_the_issue_20_session_moved_logger_csv_limit_hit_once_ends_converged_as_run(tmp_path):
    config = ROOT / "configs/ilc_qp.yaml"
    sets = ("--set", "input_limits=[-0.5, 0.5]", "--set", "controller.init=zeros")
    folder = tmp_path / "lab" / "session"
    issued = cli("learn", "init", config, "--session", folder, *sets)
    columns = ("--columns", "t=time,x=X_pos,y=Y_pos")
    errors, notes = [], 0
    for k in range(30):
        if k == 2:  # moved and renamed mid-way
            moved = tmp_path / "office" / "session-copy"
            moved.parent.mkdir()
            shutil.move(folder, moved)
            folder = moved
        plain = tmp_path / f"plain-{k}.csv"
        machine.answer(folder / "config.yaml", folder / Path(issued["next"]).name, plain)
        logged = logger_file(plain, tmp_path / f"daq-{k}.csv")
        issued = cli("learn", "step", folder, "--measured", logged, *(columns if k == 0 else ()))
        errors.append(issued["error"])
        if issued["next"] is None and issued["held"]:  # the limit, hit once: go on wider
            notes += 1
            issued = cli("learn", "go-on", folder, "--limits=-20,20", "--note", "drive allows 20")
        if issued["next"] is None:
            break
    assert notes == 1 and issued["status"] == "converged"
    expected = run_experiment(
        load_config(config, ["input_limits=[-20, 20]", "controller.init=zeros"])
    )
    np.testing.assert_allclose(errors, expected.error_history, rtol=1e-9)
    recorded = json.loads((folder / "session.json").read_text())
    assert [n["action"] for n in recorded["notes"]] == ["limits"]
    assert recorded["notes"][0]["note"] == "drive allows 20"
    cli("learn", "export", folder, "--out", tmp_path / "final.csv")
    final = np.loadtxt(tmp_path / "final.csv", delimiter=",", skiprows=2)
    np.testing.assert_allclose(final[:, 1:], expected.inputs[-1], rtol=1e-9, atol=1e-12)


def test_go_on_is_refused_where_there_is_nothing_to_go_on_from(session):
    folder, _ = session
    assert "nothing to go on from: the session waits for the answer to input-001.csv" in (
        error_line("learn", "go-on", folder, "--clip")
    )
    assert "--limits: expected LOW,HIGH" in error_line("learn", "go-on", folder, "--limits", "5")


def test_a_stopped_session_goes_on_only_when_asked_and_the_choice_is_recorded(tmp_path):
    config = ROOT / "configs/ilc_qp.yaml"
    folder = tmp_path / "s"
    issued = cli(
        "learn", "init", config, "--session", folder, "--set", "controller.max_iterations=1"
    )
    for k in range(2):
        issued = step(folder, issued, tmp_path, k)
    assert issued["next"] is None and issued["status"] == "max_iterations"
    assert "--trials N runs N more" in error_line("learn", "go-on", folder, "--clip")
    issued = cli("learn", "go-on", folder, "--trials", "1", "--note", "one more")
    assert Path(issued["next"]).name == "input-002.csv"
    issued = step(folder, issued, tmp_path, 2)
    assert issued["error"] == pytest.approx(0.016) and issued["next"] is None
    notes = json.loads((folder / "session.json").read_text())["notes"]
    assert notes == [
        {"step": 3, "action": "more_trials", "limits": None, "trials": 1, "note": "one more"}
    ]


def test_unreadable_measured_files_and_folders_are_one_line(session, tmp_path):
    folder, _ = session
    fifo = tmp_path / "fifo.csv"
    os.mkfifo(fifo)  # nothing writes to it: a plain read would wait for ever
    sparse = tmp_path / "huge.csv"
    with open(sparse, "wb") as f:
        f.truncate(3 * 2**30)
    for path, expected in (
        ("/dev/zero", "/dev/zero: not a regular file"),
        (fifo, "fifo.csv: not a regular file"),
        (sparse, "huge.csv: too large"),
        (tmp_path, "is a directory"),
    ):
        assert expected in error_line("learn", "step", folder, "--measured", path)
    elsewhere = tmp_path / "not-a-session"
    elsewhere.mkdir()
    line = error_line("learn", "step", elsewhere, "--measured", fifo)
    assert "not a learning session (no session.json)" in line
    assert list(elsewhere.iterdir()) == []  # no .lock left in a folder that is not a session
