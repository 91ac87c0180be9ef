"""`ilctrack learn serve`, the warm step server, against the cold `learn step`: every outcome
(accepted, refused, held at a limit, converged, ended) gives the same output, exit code and
files with and without the server, on plants, limits and laws not in the repo; a server
stopped or killed at any moment leaves a session that steps on cold; one server per session;
a moved session is not served by its old server; the client imports only the standard library
before a server answers. Real processes throughout: the server and every step are
subprocesses, as on a lab machine."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from ilctrack.sessions import guard, served, server
from ilctrack.sessions.exchange import SessionError

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("machine", ROOT / "examples/simulated_machine.py")
machine = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(machine)

pytestmark = pytest.mark.skipif(not served.available(), reason="needs AF_UNIX and fork")


def ilctrack(*args, cwd: Path, cold: bool = False) -> subprocess.CompletedProcess:
    """The program, as a machine's script runs it (``python -m ilctrack``, the console
    script's own entry)."""
    env = dict(os.environ)
    env.pop("ILCTRACK_NO_SERVE", None)
    if cold:
        env["ILCTRACK_NO_SERVE"] = "1"
    return subprocess.run(
        [sys.executable, "-m", "ilctrack", *map(str, args)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


class Server:
    """``learn serve FOLDER`` in the background; its output lines as they come."""

    def __init__(self, folder: Path, *extra: str) -> None:
        self.log = folder.parent / f"serve-{folder.name}-{time.monotonic_ns()}.log"
        self.handle = open(self.log, "w")  # noqa: SIM115 - closed in stop()
        self.process = subprocess.Popen(
            [sys.executable, "-m", "ilctrack", "learn", "serve", str(folder), *extra],
            stdout=self.handle,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.wait_for("serving ")

    def lines(self) -> list[str]:
        return self.log.read_text().splitlines()

    def wait_for(self, text: str, timeout: float = 120.0) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            found = [line for line in self.lines() if text in line]
            if found:
                return found[-1]
            if self.process.poll() is not None and not any(text in x for x in self.lines()):
                raise AssertionError(f"learn serve exited: {self.lines()}")
            time.sleep(0.05)
        raise AssertionError(f"learn serve never said {text!r}: {self.lines()}")

    def steps(self) -> int:
        return sum(": step: process" in line for line in self.lines())

    def stop(self, sig=signal.SIGTERM) -> int:
        """Send ``sig`` (None: none, it stops by itself) and wait for the exit code."""
        if sig is not None and self.process.poll() is None:
            self.process.send_signal(sig)
        code = self.process.wait(timeout=60)
        self.handle.close()
        return code


@pytest.fixture
def servers():
    started: list[Server] = []
    yield lambda folder, *extra: started.append(Server(folder, *extra)) or started[-1]
    for s in started:  # only the servers this test started, by their own handle
        if s.process.poll() is None:
            s.process.kill()
            s.process.wait(timeout=60)
        s.handle.close()


def lab_config(tmp_path: Path, *, gain: float, law: dict, limits, N: int = 40) -> Path:
    """A double integrator whose plant moves at ``gain`` of the model's velocity (a mismatch
    the repo's configs do not hold), N samples, starting from zero input."""
    data = yaml.safe_load((ROOT / "configs/ilc_qp.yaml").read_text())
    data.update(name="lab", dt=8.0 / N, duration=8.0, input_limits=limits)
    data["plant"]["A"] = [[0, gain, 0, 0], [0, 0, 0, 0], [0, 0, 0, gain], [0, 0, 0, 0]]
    data["controller"] = {"init": "zeros", **law}
    data.pop("collocation", None)
    config = tmp_path / "lab.yaml"
    config.write_text(yaml.safe_dump(data))
    return config


def session_files(folder: Path) -> dict[str, bytes]:
    """Every file of the session, as bytes, without the server's socket and lock and the
    step lock (present in one copy and not the other)."""
    skip = {served.SOCKET_FILE, served.SERVE_LOCK_FILE, guard.LOCK_FILE}
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name not in skip
    }


def drive(lab: Path, plant: Path, log: list, *, cold: bool) -> dict:
    """One session through accepted trials, refusals, a hold at the limits, its end and a
    step after it, each step's (exit code, stdout, stderr) appended to ``log``. ``lab`` holds
    the session ``s``; every path is relative to ``lab``, so two copies print alike."""

    def step(measured: str, *extra: str) -> subprocess.CompletedProcess:
        done = ilctrack("learn", "step", "s", "--measured", measured, *extra, cwd=lab, cold=cold)
        log.append(("step", done.returncode, done.stdout, done.stderr))
        return done

    def status() -> dict:  # where the session stands, read as the machine's script would
        meta = json.loads((lab / "s" / "session.json").read_text())
        pending = meta["pending"]
        return {"next": None if pending is None else f"s/{pending['file']}", **meta}

    (lab / "junk.csv").write_text("t,x,y\n0.1,1,2\n")
    assert step("junk.csv").returncode == 2  # answers nothing: refused in one line
    assert step("missing.csv").returncode == 2
    previous = None
    for k in range(40):
        issued = status()["next"]
        if issued is None:
            if status()["held"]:  # held at the limits: go on with wider ones
                go = ilctrack("learn", "go-on", "s", "--limits=-30,30", "--note", "n", cwd=lab)
                log.append(("go-on", go.returncode, go.stdout, go.stderr))
                continue
            break
        measured = f"m-{k}.csv"
        machine.answer(plant, lab / issued, lab / measured)
        extra = ("--json",) if k % 3 == 1 else ("-q",) if k % 3 == 2 else ()
        step(measured, *extra)
        if previous is not None and k == 3:
            assert step(previous).returncode == 2  # an answer to an older input
        previous = measured
    assert step(previous).returncode == 2  # after the end: nothing waits for a measurement
    return json.loads(ilctrack("learn", "status", "s", "--json", cwd=lab).stdout)


LAWS = [  # (law, input limits, how the session ends, whether the limits hold it once)
    (
        {"kind": "ilc_qp", "max_iterations": 20, "tolerance": 0.02, "norm": "inf"},
        [-0.4, 0.4],
        "converged",
        True,
    ),
    (
        {"kind": "ilc_mf", "max_iterations": 4, "tolerance": 1e-9, "norm": "inf"},
        [-30.0, 30.0],
        "max_iterations",
        False,
    ),
]


@pytest.mark.slow
@pytest.mark.parametrize(
    "law,limits,end,held", LAWS, ids=["ilc_qp-held-converged", "ilc_mf-requests"]
)
def test_served_and_cold_steps_give_the_same_outputs_and_files(
    tmp_path, servers, law, limits, end, held
):
    config = lab_config(tmp_path, gain=0.65, law=law, limits=limits)
    warm, cold = tmp_path / "warm", tmp_path / "cold"
    warm.mkdir()
    done = ilctrack("learn", "init", config, "--session", "s", cwd=warm, cold=True)
    assert done.returncode == 0, done.stderr
    shutil.copytree(warm / "s", cold / "s")
    plant = tmp_path / "plant.yaml"
    shutil.copyfile(warm / "s" / "config.yaml", plant)
    data = yaml.safe_load(plant.read_text())
    data["plant"] = yaml.safe_load(config.read_text())["plant"]
    plant.write_text(yaml.safe_dump(data))

    serving = servers(warm / "s")
    with_server: list = []
    warm_end = drive(warm, plant, with_server, cold=False)
    without: list = []
    cold_end = drive(cold, plant, without, cold=True)
    assert warm_end["status"] == cold_end["status"] == end
    assert any(kind == "go-on" for kind, *_ in with_server) == held
    requests = [n for n in cold_end["files"]["issued"] if n.startswith("request-")]
    assert bool(requests) == (law["kind"] == "ilc_mf")  # its extra experiments
    assert serving.steps() == sum(kind == "step" for kind, *_ in with_server)  # all served
    assert with_server == without
    assert session_files(warm / "s") == session_files(cold / "s")
    codes = [code for _, code, _, _ in without]
    assert 2 in codes and 0 in codes
    assert serving.stop() == 0
    assert not (warm / "s" / served.SOCKET_FILE).exists()


def init_session(tmp_path: Path, name: str = "s") -> tuple[Path, Path]:
    config = lab_config(
        tmp_path, gain=0.9, law={"kind": "ilc_qp", "max_iterations": 30, "norm": "2"}, limits=None
    )
    done = ilctrack("learn", "init", config, "--session", name, cwd=tmp_path, cold=True)
    assert done.returncode == 0, done.stderr
    return tmp_path / name, config


def answer(folder: Path, config: Path, k: int) -> Path:
    pending = json.loads((folder / "session.json").read_text())["pending"]["file"]
    measured = folder.parent / f"answer-{folder.name}-{k}.csv"
    machine.answer(config, folder / pending, measured)
    return measured


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGTERM", "SIGINT", "SIGKILL"])
def test_a_stopped_or_killed_server_leaves_a_session_that_steps_on_cold(tmp_path, servers, how):
    folder, config = init_session(tmp_path)
    serving = servers(folder)
    done = ilctrack("learn", "step", folder, "--measured", answer(folder, config, 0), cwd=tmp_path)
    assert done.returncode == 0 and serving.steps() == 1, done.stderr
    status = ilctrack("learn", "status", folder, cwd=tmp_path)
    assert f"served: by learn serve (pid {serving.process.pid})" in status.stdout
    code = serving.stop(getattr(signal, how))
    if how == "SIGKILL":
        assert (folder / served.SOCKET_FILE).exists()  # stale: nobody listens
    else:
        assert code == 0 and not (folder / served.SOCKET_FILE).exists()
        assert serving.lines()[-1].startswith("learn serve: stopped: ")
    assert served.probe(str(folder)) is None
    status = ilctrack("learn", "status", folder, cwd=tmp_path)
    assert "served: no" in status.stdout
    done = ilctrack("learn", "step", folder, "--measured", answer(folder, config, 1), cwd=tmp_path)
    assert done.returncode == 0 and "measured trial 1" in done.stdout, done.stderr
    again = servers(folder)  # a new server takes over a stale socket
    done = ilctrack("learn", "step", folder, "--measured", answer(folder, config, 2), cwd=tmp_path)
    assert done.returncode == 0 and "measured trial 2" in done.stdout and again.steps() == 1


@pytest.mark.slow
def test_one_server_per_session_and_a_moved_session_is_stepped_cold(tmp_path, servers):
    folder, config = init_session(tmp_path)
    serving = servers(folder)
    second = ilctrack("learn", "serve", folder, cwd=tmp_path)
    assert second.returncode == 2 and "Traceback" not in second.stderr
    (line,) = second.stderr.strip().splitlines()
    assert f"already served by `ilctrack learn serve` (pid {serving.process.pid})" in line
    moved = tmp_path / "moved"
    folder.rename(moved)
    done = ilctrack("learn", "step", moved, "--measured", answer(moved, config, 0), cwd=tmp_path)
    assert done.returncode == 0 and "measured trial 0" in done.stdout, done.stderr
    assert serving.steps() == 0  # the old server serves the old folder only
    assert "gone (the session was moved or removed)" in serving.wait_for("stopped: ")
    assert serving.stop(None) == 0


@pytest.mark.slow
def test_the_session_lock_and_idle_timeout_hold_for_a_served_step(tmp_path, servers):
    folder, config = init_session(tmp_path)
    serving = servers(folder, "--idle-timeout", "3")
    measured = answer(folder, config, 0)
    with guard.locked(folder):  # another step under way
        hot = ilctrack("learn", "step", folder, "--measured", measured, cwd=tmp_path)
        cold = ilctrack("learn", "step", folder, "--measured", measured, cwd=tmp_path, cold=True)
    assert serving.steps() == 1
    assert (hot.returncode, hot.stdout, hot.stderr) == (cold.returncode, cold.stdout, cold.stderr)
    assert hot.returncode == 2 and "another `learn step` is running" in hot.stderr
    assert "idle for 3 s" in serving.wait_for("stopped: ", timeout=60)
    assert serving.stop(None) == 0


@pytest.mark.slow
def test_a_served_step_imports_only_the_standard_library_in_the_client(tmp_path, servers):
    folder, config = init_session(tmp_path)
    servers(folder)
    done = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "ilctrack", "learn", "step", str(folder)]
        + ["--measured", str(answer(folder, config, 0))],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0 and "measured trial 0" in done.stdout
    imported = {line.split("|")[-1].strip() for line in done.stderr.splitlines() if "|" in line}
    assert "ilctrack.sessions.served" in imported
    for heavy in ("numpy", "typer", "pydantic", "rich", "yaml", "ilctrack.cli.app"):
        assert heavy not in imported, heavy


def test_the_session_argument_of_a_step():
    arg = served.session_argument
    assert arg(["s", "--measured", "m.csv"]) == "s"
    assert arg(["--measured=m.csv", "-q", "lab/s", "--columns", "x=a"]) == "lab/s"
    assert arg(["--measured", "m.csv", "s", "--json", "--resample", "--units-row"]) == "s"
    assert arg(["s", "--help"]) is None  # typer answers, cold
    assert arg(["s", "t", "--measured", "m.csv"]) is None
    assert arg(["--measured", "m.csv"]) is None
    assert arg(["s", "--measured"]) is None
    assert arg(["s", "--clip"]) is None  # not an option of a step: typer says so


def test_no_server_no_socket_and_another_platform(tmp_path, monkeypatch):
    assert served.step_if_served(["learn", "step", str(tmp_path), "--measured", "m"]) is None
    assert served.probe(str(tmp_path)) is None
    monkeypatch.setattr(server, "available", lambda: False)
    with pytest.raises(SessionError, match="needs Unix domain sockets and fork"):
        server.serve(tmp_path, run_step=lambda argv: 0)


@pytest.mark.slow
def test_a_ctrl_c_of_the_client_is_passed_on_to_the_served_step(tmp_path, servers):
    config = lab_config(
        tmp_path, gain=0.7, law={"kind": "ilc_qp", "norm": "2"}, limits=None, N=10_000
    )
    done = ilctrack("learn", "init", config, "--session", "s", cwd=tmp_path, cold=True)
    assert done.returncode == 0, done.stderr
    folder = tmp_path / "s"
    measured = answer(folder, config, 0)
    before = (folder / "session.json").read_bytes()
    serving = servers(folder)
    env = {k: v for k, v in os.environ.items() if k != "ILCTRACK_NO_SERVE"}
    client = subprocess.Popen(
        [sys.executable, "-m", "ilctrack", "learn", "step", "s", "--measured", str(measured)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    serving.wait_for("step: process")  # the step runs in the server's forked process
    client.send_signal(signal.SIGINT)
    out, err = client.communicate(timeout=120)
    after = (folder / "session.json").read_bytes()
    again = ilctrack("learn", "step", "s", "--measured", measured, cwd=tmp_path, cold=True)
    if client.returncode == 130:  # stopped as a cold step is: nothing written, one line
        assert (out, err) == ("", "interrupted: no result written\n")
        assert after == before
        assert again.returncode == 0 and "measured trial 0" in again.stdout, again.stderr
    else:  # the step had finished before the Ctrl-C arrived: a retry says so
        assert client.returncode == 0 and "measured trial 0" in out
        assert again.returncode == 2 and "already answered" in again.stderr
    assert serving.stop() == 0


def test_the_client_knows_every_option_of_learn_step_and_no_other():
    """served._VALUED and _FLAGS are a copy of `learn step`'s options (the client may not
    import typer): an option added to the command and not here would step cold (safe, but
    slow); one here and not in the command would be sent to a server that refuses it."""
    import typer.main

    from ilctrack.cli.app import app

    command = typer.main.get_command(app).commands["learn"].commands["step"]
    valued, flags = set(), set()
    for param in command.params:
        if param.param_type_name == "option":
            names = set(param.opts) | set(param.secondary_opts)
            (flags if param.is_flag else valued).update(names)
    flags.discard("--help")
    assert valued == served._VALUED
    assert flags == served._FLAGS
