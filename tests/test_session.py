"""Learning sessions on a machine (ilctrack learn), driven through the real CLI, with a
simulated plant standing in for the machine as a separate step (examples/simulated_machine.py,
numpy and scipy only) that reads each issued CSV and writes the measured one."""

import importlib.util
import json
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
    return line


def drive(config: Path, session: Path, trials: int, overrides=()) -> list[float]:
    """A whole session: init, then for each issued file the machine answers and we step."""
    sets = [a for o in overrides for a in ("--set", o)]
    issued = cli("learn", "init", config, "--session", session, *sets)
    plant = session / "config.yaml"  # the resolved config: the machine's plant, x0 and names
    errors = []
    for k in range(10_000):
        measured = session.parent / f"measured-by-machine-{k}.csv"
        machine.answer(plant, Path(issued["next"]), measured)
        issued = cli("learn", "step", session, "--measured", measured)
        if issued["error"] is not None:
            errors.append(issued["error"])
        if len(errors) == trials:
            return errors
    raise AssertionError("the session never produced the trials")


@pytest.mark.parametrize(
    "kind,overrides",
    [
        ("ilc_qp", ()),
        ("ilc_lqr", ()),
        ("ilc_mf", ("controller.max_iterations=8",)),
        ("ilc_mf", ("controller.max_iterations=4", "x0=[0.05, 0, -0.05, 0]")),
        ("ilc_mf", ("controller.max_iterations=4", "controller.step=bb_safeguarded")),
        ("ilc_pd", ("controller.max_iterations=8",)),
        ("ilc_norm_optimal", ("controller.max_iterations=6",)),
        ("ilc_gradient", ("controller.max_iterations=6",)),
        ("ilc_constrained", ("controller.max_iterations=4",)),
    ],
)
def test_a_session_matches_ilctrack_run_on_the_same_plant(tmp_path, kind, overrides):
    config = ROOT / "configs" / f"{ {'ilc_constrained': 'constrained'}.get(kind, kind) }.yaml"
    expected = run_experiment(load_config(config, list(overrides)))
    errors = drive(config, tmp_path / "s", len(expected.error_history), overrides)
    np.testing.assert_allclose(errors, expected.error_history, rtol=1e-9)
    session = tmp_path / "s"
    last = len(expected.error_history) - 1
    issued_last = np.loadtxt(session / f"input-{last:03d}.csv", delimiter=",", skiprows=2)
    np.testing.assert_allclose(issued_last[:, 1:], expected.inputs[-1], rtol=1e-9, atol=1e-12)
    # the model-free law asked for its time-reversed trials, named so in the files
    requests = sorted(p.name for p in session.glob("request-*.csv"))
    if kind == "ilc_mf":
        kinds = {r.split("-", 3)[3] for r in requests}
        assert kinds <= {"time_reversed_error.csv", "zero_input.csv", "gradient_direction.csv"}
        # per update one reversed trial (and the safeguarded step's direction trial), plus
        # the zero-input trial that measures the free response once when x0 != 0
        per_update = 2 if "bb_safeguarded" in "".join(overrides) else 1
        zero = 1 if "x0" in "".join(overrides) else 0
        # the run's last trial ended it (its stopping rules hold in the session too), so
        # no request follows it
        assert len(requests) == per_update * (len(errors) - 1) + zero
    else:
        assert requests == []


def test_a_learning_only_config_needs_no_plant(tmp_path):
    data = yaml.safe_load((ROOT / "configs/ilc_qp.yaml").read_text())
    del data["plant"]
    config = tmp_path / "machine.yaml"
    config.write_text(yaml.safe_dump(data))
    issued = cli("learn", "init", config, "--session", tmp_path / "s")
    assert Path(issued["next"]).name == "input-000.csv"
    assert "plant: run simulates the actual plant" in error_line("run", config)


@pytest.fixture
def started(tmp_path):
    config = ROOT / "configs/ilc_qp.yaml"
    session = tmp_path / "s"
    issued = cli("learn", "init", config, "--session", session)
    measured = tmp_path / "m.csv"
    machine.answer(config, Path(issued["next"]), measured)
    return session, measured


def edit(path: Path, change) -> Path:
    lines = path.read_text().splitlines()
    out = path.with_name("edited-" + path.name)
    out.write_text("\n".join(change(lines)) + "\n")
    return out


@pytest.mark.parametrize(
    "change,expected",
    [
        (
            lambda x: [
                x[0],
                x[1],
                *(l.replace("0.1", "0.11", 1) if i == 0 else l for i, l in enumerate(x[2:])),
            ],
            "line 3: t = 0.11, expected 0.1 (sample time dt = 0.1",
        ),
        (
            lambda x: [x[0], "t,x", *(",".join(l.split(",")[:2]) for l in x[2:])],
            "line 2: columns t,x; expected t,x,y (missing y)",
        ),
        (lambda x: [x[0], "t,x,z", *x[2:]], "line 2: columns t,x,z; expected t,x,y"),
        (lambda x: x[:50], "48 samples, expected N = 100"),
        (
            lambda x: [*x[:10], x[10].rsplit(",", 1)[0] + ",nan", *x[11:]],
            "line 11: a value is not finite",
        ),
        (
            lambda x: [*x[:10], x[10].rsplit(",", 1)[0]],
            "line 11: 2 values, expected 3 (truncated?)",
        ),
        (lambda x: x[1:], "does not say which input it answers"),
        (lambda x: [x[0].replace("sha256=", "sha256=0"), *x[1:]], "(an answer to another input?)"),
    ],
    ids=[
        "sample time",
        "missing column",
        "renamed column",
        "truncated",
        "NaN",
        "short row",
        "no answer line",
        "wrong hash",
    ],
)
def test_a_bad_measured_file_is_one_line_and_changes_nothing(started, change, expected):
    session, measured = started
    before = {p.name: p.read_bytes() for p in session.iterdir()}
    line = error_line("learn", "step", session, "--measured", edit(measured, change))
    assert line.startswith("error: ") and expected in line, line
    assert {p.name: p.read_bytes() for p in session.iterdir()} == before


def test_an_answer_to_an_older_input_is_refused_and_nothing_is_overwritten(started):
    session, measured = started
    cli("learn", "step", session, "--measured", measured)
    recorded = (session / "measured-000.csv").read_bytes()
    # a step retried after it went through: recognised as the accepted answer, not "another"
    line = error_line("learn", "step", session, "--measured", measured)
    assert "input-000.csv was already answered: accepted as measured-000.csv" in line, line
    assert "waits for input-001.csv" in line
    assert (session / "measured-000.csv").read_bytes() == recorded


def test_a_step_cut_short_can_be_repeated_and_a_session_resumes_elsewhere(started, tmp_path):
    session, measured = started
    # a kill after the answer was copied in but before session.json moved on
    import shutil

    from ilctrack.sessions import session as sessions

    real = sessions._save_meta

    def killed(folder, meta):
        raise KeyboardInterrupt

    sessions._save_meta = killed
    try:
        result = runner.invoke(app, ["learn", "step", str(session), "--measured", str(measured)])
        assert result.exit_code == 130
    finally:
        sessions._save_meta = real
    # the same step again goes through, and the session, moved to another folder, goes on
    moved = tmp_path / "elsewhere"
    shutil.copytree(session, moved)
    issued = cli("learn", "step", moved, "--measured", measured)
    assert Path(issued["next"]).name == "input-001.csv" and issued["error"] == pytest.approx(0.4)
    status = cli("learn", "status", moved)
    assert status["errors"] == [pytest.approx(0.4)] and (moved / "progress.png").stat().st_size


def test_resampling_is_asked_for_and_interpolates(started):
    session, measured = started
    lines = measured.read_text().splitlines()
    rows = np.array([[float(v) for v in l.split(",")] for l in lines[2:]])
    t_fine = np.linspace(0.05, 10.0, 400)
    fine = np.column_stack([t_fine, *(np.interp(t_fine, rows[:, 0], rows[:, j]) for j in (1, 2))])
    resampled = measured.with_name("fine.csv")
    resampled.write_text(
        "\n".join([lines[0], lines[1], *(",".join(repr(float(v)) for v in r) for r in fine)]) + "\n"
    )
    assert "400 samples, expected N = 100" in error_line(
        "learn", "step", session, "--measured", resampled
    )
    issued = cli("learn", "step", session, "--measured", resampled, "--resample")
    assert issued["error"] == pytest.approx(0.4, rel=1e-3)


def test_issued_inputs_respect_the_limits_clipped_or_refused(tmp_path):
    config = ROOT / "configs/ilc_qp.yaml"
    limits = ("--set", "input_limits=[-0.5, 0.5]", "--set", "controller.init=zeros")
    session = tmp_path / "s"
    issued = cli("learn", "init", config, "--session", session, *limits)
    machine.answer(config, Path(issued["next"]), tmp_path / "m0.csv")
    # the measured trial is data: kept, and the next input is held back, not issued
    result = runner.invoke(
        app, ["learn", "step", str(session), "--measured", str(tmp_path / "m0.csv")]
    )
    assert (
        result.exit_code == 0 and "the next input leaves input_limits [-0.5, 0.5]" in result.output
    )
    assert not (session / "input-001.csv").exists()
    status = cli("learn", "status", session)
    assert status["next"] is None and "input_limits" in status["held"]
    assert len(status["errors"]) == 1 and status["status"] is None
    line = error_line("learn", "step", session, "--measured", tmp_path / "m0.csv")
    assert "nothing is waiting" in line and "input_limits" in line
    clipped = tmp_path / "c"
    issued = cli("learn", "init", config, "--session", clipped, "--clip", *limits)
    machine.answer(config, Path(issued["next"]), tmp_path / "m1.csv")
    result = runner.invoke(
        app, ["learn", "step", str(clipped), "--measured", str(tmp_path / "m1.csv")]
    )
    assert result.exit_code == 0 and "it was clipped" in result.output
    u = np.loadtxt(clipped / "input-001.csv", delimiter=",", skiprows=2)[:, 1:]
    assert np.abs(u).max() == pytest.approx(0.5)


def test_mpc_is_not_a_learning_session(tmp_path):
    line = error_line("learn", "init", ROOT / "configs/mpc.yaml", "--session", tmp_path / "s")
    assert "controller.kind: mpc does not learn" in line


def test_export_writes_every_trial_with_its_times(tmp_path):
    result = runner.invoke(
        app,
        ["run", str(ROOT / "configs/ilc_qp.yaml"), "-q", "--json", "--results-dir", str(tmp_path)],
    )
    folder = Path(json.loads(result.stdout)["folder"])
    assert runner.invoke(app, ["export", str(folder), "--csv", "-q"]).exit_code == 0
    trials = np.load(folder / "trials.npz")
    for k in range(trials["u"].shape[0]):
        table = np.loadtxt(folder / "csv" / f"trial-{k:03d}.csv", delimiter=",", skiprows=1)
        np.testing.assert_array_equal(table[:, 0], trials["t_u"])
        np.testing.assert_array_equal(table[:, 1:3], trials["u"][k])
        np.testing.assert_array_equal(table[:, 3], trials["t_y"])
        np.testing.assert_array_equal(table[:, 4:6], trials["y"][k])
        np.testing.assert_array_equal(table[:, 6:8], trials["reference"])
    header = (folder / "csv" / "trial-000.csv").read_text().splitlines()[0]
    assert header == "t_u,a_x,a_y,t_y,x,y,x_ref,y_ref"


@pytest.mark.slow
def test_the_tutorial_runs_as_written(tmp_path):
    # every command of docs/learn-on-your-machine.md, in order, in a fresh folder
    import re
    import shlex
    import subprocess
    import sys

    text = (ROOT / "docs/learn-on-your-machine.md").read_text()
    commands = [
        line
        for block in re.findall(r"```sh\n(.*?)```", text, re.S)
        for line in block.splitlines()
        if line.strip() and not line.startswith("#")
    ]
    assert len(commands) >= 5
    env = {"PATH": f"{Path(sys.executable).parent}:/usr/bin:/bin", "ILCTRACK_ROOT": str(ROOT)}
    for command in commands:
        done = subprocess.run(
            ["bash", "-c", command.replace("$ILCTRACK_ROOT", shlex.quote(str(ROOT)))],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=120,
            env=env,
        )
        assert done.returncode == 0, (command, done.stdout, done.stderr)
    assert (tmp_path / "session" / "progress.png").is_file()
    # the files the text shows are the files the commands wrote, line for line up to "..."
    shown = {
        "# ilctrack issued:": tmp_path / "session" / "input-000.csv",
        "# ilctrack answers:": tmp_path / "trial-000.csv",
    }
    blocks = re.findall(r"```\n(# ilctrack .*?)```", text, re.S)
    # the data logger's layout of trial-000.csv ("Files from a data logger"): its answer line is
    # the file's, and its rows are the file's rows under the --columns map the text gives
    (logger,) = [block for block in blocks if "\n# logger " in block]
    blocks.remove(logger)
    columns = dict(
        pair.split("=") for pair in re.search(r"--columns (\S+)`", text).group(1).split(",")
    )
    lines = [line for line in logger.splitlines() if line != "..."]
    written = (tmp_path / "trial-000.csv").read_text().splitlines()
    assert lines[0] == written[0]
    table = [line for line in lines[1:] if not line.startswith("#")]
    header = table[0].split(";")
    for row, plain in zip(table[1:], written[2:], strict=False):
        cells = dict(zip(header, row.split(";"), strict=True))
        assert [cells[columns[name]] for name in written[1].split(",")] == plain.split(",")
    assert len(blocks) == len(shown)
    for block in blocks:
        (path,) = [p for start, p in shown.items() if block.startswith(start)]
        lines = [line for line in block.splitlines() if line != "..."]
        lines = [line for line in lines if not line.endswith(",...")]
        written = path.read_text().splitlines()
        assert written[: len(lines)] == lines, path.name
    # the errors the text quotes, as `learn status` measured them
    status = subprocess.run(
        ["bash", "-c", "ilctrack learn status session --json"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    quoted = re.search(r"falls by 0.2 per trial \(([^)]*)\)", text).group(1)
    measured = json.loads(status.stdout)["errors"]
    np.testing.assert_allclose(measured, [float(v) for v in quoted.split(", ")], rtol=1e-9)


def test_the_bring_your_own_plant_tutorial_runs_as_written(tmp_path):
    import re
    import subprocess
    import sys

    text = (ROOT / "docs/bring-your-own-plant.md").read_text()
    blocks = re.findall(r"```sh\n(.*?)```", text, re.S)
    assert len(blocks) >= 4
    env = {"PATH": f"{Path(sys.executable).parent}:/usr/bin:/bin", "ILCTRACK_ROOT": str(ROOT)}
    for block in blocks:  # a block is one bash script (it may hold a here-document)
        done = subprocess.run(
            ["bash", "-e", "-c", block],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=300,
            env=env,
        )
        assert done.returncode == 0, (block, done.stdout, done.stderr)
    # the numbers the text quotes
    run = sorted(p for p in (tmp_path / "results").iterdir() if p.name.endswith("-msd_qp"))[0]
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["iterations"] == 6 and metrics["plant_trials"] == 7
    np.testing.assert_allclose(
        metrics["error_history"], [0.5, 0.057, 0.019, 0.0090, 0.0036, 0.0012, 0.00036], rtol=0.06
    )
    (limited,) = [p for p in (tmp_path / "results").iterdir() if p.name.endswith("-msd_limited")]
    metrics = json.loads((limited / "metrics.json").read_text())
    assert metrics["max_abs_input"] == pytest.approx(0.8, abs=1e-9)
    assert metrics["limit_violation"] == 0 and metrics["final_error"] == pytest.approx(
        0.121, abs=1e-3
    )
    finals = {}
    for name in ("msd_offset_free", "msd_mpc_ilc"):
        folder = sorted(p for p in (tmp_path / "results").rglob(f"*-{name}") if p.is_dir())[-1]
        finals[name] = json.loads((folder / "metrics.json").read_text())
    assert finals["msd_offset_free"]["final_error"] == pytest.approx(0.014, abs=5e-4)
    assert finals["msd_mpc_ilc"]["iterations"] == 2 and finals["msd_mpc_ilc"]["plant_trials"] == 3
    assert finals["msd_mpc_ilc"]["final_error"] == pytest.approx(0.00018, rel=0.05)
    import ilctrack

    for name, held in (("msd_mpc", 0.0070), ("msd_offset_free", 0.0016)):  # end of the hold
        result = ilctrack.run(ilctrack.load_config(tmp_path / f"{name}.yaml"))
        hold = (result.t_y > 5.5) & (result.t_y < 6.6)
        error = np.abs(result.reference - result.outputs[-1])[hold].max()
        assert error == pytest.approx(held, abs=1e-4), name


def as_logger(measured: Path, out: Path, *, answer_line: bool = True) -> Path:
    """The machine's measured file as a data logger writes it (standard library only): ';'
    separated, a comment, channels renamed (t -> time, x -> pos_x, y -> pos_y) and in
    another order, two extra channels, a units row marked '# units:'."""
    lines = measured.read_text().splitlines()
    rows = [line.split(",") for line in lines[2:]]
    text = [lines[0]] if answer_line else []
    text += ["# logger ACME-7, channel dump", "# units: s;;m;V;m", "time;status;pos_y;volts;pos_x"]
    text += [f"{t};OK;{y};12.0;{x}" for t, x, y in rows]
    out.write_text("\n".join(text) + "\n")
    return out


@pytest.mark.slow
def test_a_logger_csv_is_read_with_its_column_map_kept_in_the_session(tmp_path):
    config = ROOT / "configs/ilc_qp.yaml"
    session = tmp_path / "s"
    issued = cli("learn", "init", config, "--session", session)
    expected = run_experiment(load_config(config)).error_history
    errors = []
    for k in range(3):
        plain = tmp_path / f"plain-{k}.csv"
        machine.answer(session / "config.yaml", Path(issued["next"]), plain)
        logged = as_logger(plain, tmp_path / f"logged-{k}.csv")
        extra = ("--columns", "t=time,x=pos_x,y=pos_y") if k == 0 else ()  # then kept
        result = runner.invoke(
            app, ["learn", "step", str(session), "--measured", str(logged), *extra, "--json"]
        )
        assert result.exit_code == 0, result.output
        # the ignored channels are listed once, on stderr
        assert result.stderr.count("ignored 2 other columns: status, volts") == 1
        issued = json.loads(result.stdout)
        errors.append(issued["error"])
    np.testing.assert_allclose(errors, expected[:3], rtol=1e-9)
    assert json.loads((session / "session.json").read_text())["columns"] == {
        "t": "time",
        "x": "pos_x",
        "y": "pos_y",
    }
    # the session's copy is the plain layout, the same outputs
    copy = np.loadtxt(session / "measured-000.csv", delimiter=",", skiprows=1)
    plain = np.loadtxt(tmp_path / "plain-0.csv", delimiter=",", skiprows=2)
    np.testing.assert_array_equal(copy[:, 1:], plain[:, 1:])


def test_a_logger_file_in_other_units_or_unmapped_is_refused_with_the_line(tmp_path, started):
    session, measured = started
    logged = as_logger(measured, tmp_path / "l.csv")
    line = error_line("learn", "step", session, "--measured", logged)
    assert "line 4: columns time,status,pos_y,volts,pos_x; expected t,x,y (missing t, x, y)" in line
    mm = logged.with_name("mm.csv")
    mm.write_text(logged.read_text().replace("# units: s;;m;V;m", "# units: s;;mm;V;mm"))
    line = error_line(
        "learn", "step", session, "--measured", mm, "--columns", "t=time,x=pos_x,y=pos_y"
    )
    assert "line 3: x is in 'mm', the config's signals say 'm'" in line
    line = error_line("learn", "step", session, "--measured", logged, "--columns", "x")
    assert line == "error: --columns: 'x' is not NAME=COLUMN"


def test_the_hash_in_the_file_name_answers_as_the_docs_say(tmp_path, started):
    session, measured = started
    pending = json.loads((session / "session.json").read_text())["pending"]
    named = tmp_path / f"input-000-{pending['sha256']}.csv"
    as_logger(measured, named, answer_line=False)
    columns = ("--columns", "t=time,x=pos_x,y=pos_y")
    issued = cli("learn", "step", session, "--measured", named, *columns)
    assert issued["error"] == pytest.approx(0.4)
    assert named.name in (ROOT / "docs/learn-on-your-machine.md").read_text()  # its example


@pytest.mark.parametrize(
    "tamper",
    [
        lambda x: [x[0], x[1], x[2].replace(",", ",1", 1), *x[3:]],
        lambda x: x[1:],
        lambda x: [x[0], *(l.replace(",", ";") for l in x[1:])],
    ],
    ids=["values edited", "comment line removed (a spreadsheet)", "saved with ';'"],
)
def test_an_issued_input_edited_after_issue_is_refused(started, tamper):
    session, measured = started
    issued = session / "input-000.csv"
    original = issued.read_text()
    issued.write_text("\n".join(tamper(original.splitlines())) + "\n")
    before = {p.name: p.read_bytes() for p in session.iterdir()}
    line = error_line("learn", "step", session, "--measured", measured)
    assert f"{issued}: changed since the session wrote it" in line, line
    assert {p.name: p.read_bytes() for p in session.iterdir()} == before
    # the issued file's own line is the second check, for a session's file read alone
    from ilctrack.sessions.exchange import SessionError, read_issued

    digest = original.split("sha256=")[1].split()[0]
    with pytest.raises(SessionError, match="not the input the session issued"):
        read_issued(issued, digest=digest, names=["a_x", "a_y"], N=100)
    issued.write_text(original)
    assert read_issued(issued, digest=digest, names=["a_x", "a_y"], N=100).shape == (100, 2)


def _open_loop_learning_laws() -> list[str]:
    from ilctrack.controllers import REGISTRY

    return [k for k, s in REGISTRY.items() if s.learning and not s.closed_loop]


@pytest.mark.slow
@pytest.mark.parametrize("robust", [False, True], ids=["plain", "gain-and-q-filter"])
@pytest.mark.parametrize("kind", _open_loop_learning_laws())
def test_every_learning_law_runs_the_same_in_a_session_as_in_run(tmp_path, kind, robust):
    # The one trial loop: q_filter and learning_gain hold in a session exactly as in `run`
    # (they were dropped by sessions once), for every registered open-loop learning law.
    data = yaml.safe_load((ROOT / "configs/ilc_qp.yaml").read_text())
    own = ROOT / "configs" / f"{kind}.yaml"  # a law without defaults for every field (ilc_pd)
    controller = yaml.safe_load(own.read_text())["controller"] if own.exists() else {}
    controller |= {"kind": kind, "max_iterations": 3}
    if robust:
        controller |= {"learning_gain": 0.5, "q_filter": {"cutoff_hz": 2.0, "order": 2}}
    data["controller"] = controller
    config = tmp_path / f"{kind}.yaml"
    config.write_text(yaml.safe_dump(data))
    expected = run_experiment(load_config(config))
    errors = drive(config, tmp_path / "s", len(expected.error_history))
    np.testing.assert_allclose(errors, expected.error_history, rtol=1e-9)
    status = cli("learn", "status", tmp_path / "s")
    assert status["status"] == expected.status.value and status["next"] is None
    if robust:  # the options changed the iteration (so the comparison above can fail)
        data["controller"] = {
            k: v for k, v in controller.items() if k not in ("learning_gain", "q_filter")
        }
        config.write_text(yaml.safe_dump(data))
        plain = run_experiment(load_config(config))
        assert abs(plain.error_history[1] - expected.error_history[1]) > 1e-6


def test_a_session_stops_where_run_stops_and_issues_nothing_after(tmp_path):
    # max_iterations = 1: one update, so trial 1 is the last; a diverging plant (gain 2.5:
    # ILC-QP's error grows by 1.5 a trial) stops as `run` does, with no further input. Its
    # limits are lifted: the growth rule needs 10 rises, and from trial 6 on the input leaves
    # [-5, 5], which a session holds back (`run` only warns) before the rule can stop it
    config = ROOT / "configs/ilc_qp.yaml"
    for name, overrides in {
        "max": ("controller.max_iterations=1",),
        "diverging": (
            "plant.A.0.1=2.5",
            "plant.A.2.3=2.5",
            "controller.max_iterations=30",
            "input_limits=null",
        ),
    }.items():
        expected = run_experiment(load_config(config, list(overrides)))
        session = tmp_path / name
        errors = drive(config, session, len(expected.error_history), overrides)
        assert errors == pytest.approx(expected.error_history, rel=1e-9)
        status = cli("learn", "status", session)
        assert status["status"] == expected.status.value and status["next"] is None
        assert expected.status.value in ("max_iterations", "diverged")
        issued = sorted(p.name for p in session.glob("input-*.csv"))
        assert len(issued) == len(expected.error_history)
        line = error_line("learn", "step", session, "--measured", session.parent / "x.csv")
        assert "nothing is waiting" in line and expected.status.value in line
