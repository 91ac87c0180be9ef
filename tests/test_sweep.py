"""Sweeps: the file's schema, point expansion, the per-point row against a single run and
the criterion's closed form, and the Dask runs (local cluster, an external scheduler
with two workers, a killed worker, a killed sweep resumed). Every Dask process is started
here, on 127.0.0.1, and stopped here."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.config.load import ConfigError
from ilctrack.paper.configs import paper_config
from ilctrack.sweeps.spec import parse_sweep, run_point, tasks, trial_figures
from ilctrack.sweeps.table import read_table

BIN = Path(sys.executable).parent
VOLATILE = ("wall_time_s",)


def _base(tmp_path: Path) -> Path:
    """The paper's ILC-QP setup, 3 s (N = 30), from zeros (collocation needs 10 s)."""
    data = paper_config("ilc_qp")
    data.update(duration=3.0)
    data["controller"]["init"] = "zeros"
    path = tmp_path / "base.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _sweep_file(tmp_path: Path, gains: list[float], extra: str = "") -> Path:
    path = tmp_path / "sweep.yaml"
    path.write_text(
        f"base: {_base(tmp_path)}\n"
        "axes:\n"
        f"  plant.A.0.1: {json.dumps(gains)}\n"
        "  plant.A.2.3: {same_as: plant.A.0.1}\n" + extra
    )
    return path


def _stable(rows: list[dict]) -> list[dict]:
    return sorted(
        ({k: v for k, v in row.items() if k not in VOLATILE} for row in rows),
        key=lambda r: r["key"],
    )


# --- the file and its points -------------------------------------------------------------


def test_grid_same_as_and_controller_kind(tmp_path):
    base = _base(tmp_path)
    text = (
        f"base: {base}\naxes:\n  plant.A.0.1: {{linspace: [0.1, 2.5, 25]}}\n"
        "  plant.A.2.3: {same_as: plant.A.0.1}\n  controller.kind: [ilc_qp, ilc_lqr]\n"
    )
    sweep = parse_sweep(text, "s.yaml")
    assert len(sweep.points) == 50
    assert all(p["plant.A.0.1"] == p["plant.A.2.3"] for p in sweep.points)
    assert sweep.points[10]["plant.A.0.1"] == 0.6  # linspace's 0.6000000000000001, rounded
    resolved = tasks(sweep)
    assert all(t.config is not None for t in resolved)  # ilc_qp's `solver` dropped for LQR
    assert len({t.key for t in resolved}) == 50


def test_random_draws_are_seeded(tmp_path):
    base = _base(tmp_path)
    text = (
        f"base: {base}\naxes:\n  plant.A.0.1: {{uniform: [0.2, 1.8]}}\n"
        "  controller.tolerance: {loguniform: [0.001, 0.1]}\nrandom: {draws: 7, seed: 3}\n"
    )
    one, two = parse_sweep(text, "s.yaml"), parse_sweep(text, "s.yaml")
    assert one.points == two.points and len(one.points) == 7
    assert all(0.2 <= p["plant.A.0.1"] <= 1.8 for p in one.points)


@pytest.mark.parametrize(
    ("axes", "message"),
    [
        ("  plant.A.0.1: {linspace: [0, 1]}", "axes.plant.A.0.1: linspace must be"),
        ("  plant.A.0.1: {same_as: nowhere}", "axes.plant.A.0.1: same_as names no other axis"),
        ("  plant.A.0.1: {uniform: [0, 1]}", "axes.plant.A.0.1: uniform is a distribution"),
        ("  plant.A.0.1: []", "axes.plant.A.0.1: an empty list"),
        ("  plant.A.9.9: [1]", "axes: plant.A.9.9=1: plant.A is a list of 4"),
    ],
)
def test_bad_sweep_file_is_one_line_exit_2(tmp_path, axes, message):
    path = tmp_path / "bad.yaml"
    path.write_text(f"base: {_base(tmp_path)}\naxes:\n{axes}\n")
    with pytest.raises(ConfigError, match=message.replace(".", r"\.").replace("[", r"\[")):
        parse_sweep(path.read_text(), str(path))
    result = CliRunner().invoke(app, ["sweep", str(path)])
    assert result.exit_code == 2
    assert result.output.count("\n") == 1 and message in result.output


def test_unknown_key_names_the_field(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(f"base: {_base(tmp_path)}\naxes: {{seed: [1]}}\nrandm: {{draws: 1}}\n")
    result = CliRunner().invoke(app, ["sweep", str(path)])
    assert result.exit_code == 2 and "randm: unknown key" in result.output


def test_trial_figures():
    assert trial_figures([4.0, 2.0, 2.0, 1.0]) == {"monotone": True, "peak_transient": 1.0}
    assert trial_figures([1.0, 3.0, 0.5]) == {"monotone": False, "peak_transient": 3.0}
    assert trial_figures([1.0, math.inf])["monotone"] is False


# --- one point -----------------------------------------------------------------------------


def test_point_row_matches_a_single_run_and_the_closed_form(tmp_path):
    """The row of a point equals `ilctrack run` of the same config; for the paper's plant
    family G_actual = g G_nominal, so eq. 47's operator is (1 - g) I: every figure is
    |1 - g| (closed form)."""
    sweep = parse_sweep(_sweep_file(tmp_path, [0.5, 1.5, 2.5]).read_text(), "s.yaml")
    for task in tasks(sweep):
        g = task.values["plant.A.0.1"]
        row = run_point(task.config)
        for figure in ("eq47_norm_2", "eq47_norm_inf", "eq47_spectral_radius"):
            assert row[figure] == pytest.approx(abs(1 - g), abs=1e-8)
        overrides = [f"plant.A.0.1={g}", f"plant.A.2.3={g}"]
        args = ["run", str(tmp_path / "base.yaml"), "--json", "-q", "--results-dir"]
        args += [str(tmp_path / "runs"), *sum((["--set", o] for o in overrides), [])]
        single = CliRunner().invoke(app, args)
        assert single.exit_code == 0, single.output
        metrics = json.loads(single.stdout)["metrics"]
        assert metrics["config_hash"] == task.key
        assert row["status"] == metrics["status"]
        assert row["iterations"] == metrics["iterations"]
        assert row["final_error"] == metrics["final_error"]
        assert row["plant_trials"] == metrics["plant_trials"]
        errors = metrics["error_history"]
        assert row["monotone"] == all(b <= a for a, b in zip(errors, errors[1:], strict=False))
        # ILC-QP converges exactly for g in (0, 2): eq. 47 holds with |1 - g| < 1
        assert (row["status"] == "converged") == (0 < g < 2)


def test_invalid_point_is_a_row(tmp_path):
    sweep = parse_sweep(
        _sweep_file(tmp_path, [1.0], "  controller.tolerance: [0.01, -1]\n").read_text(), "s"
    )
    resolved = tasks(sweep)
    assert resolved[0].config is not None
    assert resolved[1].config is None and "controller.tolerance" in resolved[1].error


# --- on Dask -------------------------------------------------------------------------------


def _run_cli(*args: str) -> dict:
    result = CliRunner().invoke(app, ["sweep", *args, "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_local_cluster_sweep(tmp_path):
    """Two local workers: every point a row (invalid ones too), parquet and csv alike,
    and `compare` reads the table (resuming: test_killed_sweep_resumes_...)."""
    path = _sweep_file(tmp_path, [0.5, 1.0, 1.5, 2.5], "  controller.tolerance: [0.01, -1]\n")
    first = _run_cli(str(path), "--workers", "2", "--results-dir", str(tmp_path / "res"))
    folder = Path(first["folder"])
    assert first["points"] == 8 and first["computed"] == 4  # 4 invalid: no run
    assert first["statuses"] == {"converged": 3, "diverged": 1, "invalid_config": 4}
    for name in ("sweep.parquet", "sweep.csv", "summary.md", "convergence_map.png"):
        assert (folder / name).exists()
    rows = read_table(folder / "sweep.parquet")
    csv_rows = read_table(folder / "sweep.csv")
    assert [r["key"] for r in rows] == [r["key"] for r in csv_rows]
    assert [r["status"] for r in rows] == [r["status"] for r in csv_rows]
    # compare reads the sweep table as Table-1 rows
    result = CliRunner().invoke(app, ["compare", str(folder), "--json"])
    assert result.exit_code == 0, result.output
    assert len(json.loads(result.stdout)["rows"]) == 8


def _wait_for(predicate, timeout: float, what: str):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def _stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


@pytest.fixture
def dask_cluster(tmp_path):
    """A `dask scheduler` and two `dask worker` processes on 127.0.0.1."""
    scheduler_file = tmp_path / "scheduler.json"
    common = ["--dashboard-address", "127.0.0.1:0"]  # their HTTP servers: loopback only
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    started = [
        subprocess.Popen(
            [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0"]
            + ["--scheduler-file", str(scheduler_file), *common],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
        )
    ]
    try:
        _wait_for(scheduler_file.exists, 30, "the scheduler")
        address = json.loads(scheduler_file.read_text())["address"]
        for _ in range(2):
            started.append(
                subprocess.Popen(
                    [str(BIN / "dask"), "worker", address, "--nthreads", "1", "--nworkers", "1"]
                    + ["--host", "127.0.0.1", "--no-nanny", *common],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                    env=env,
                )
            )
        from distributed import Client

        with Client(address, timeout="20s") as client:
            client.wait_for_workers(2, timeout=60)
        yield address, started[1:]
    finally:
        for process in reversed(started):
            _stop(process)


def test_external_cluster_gives_identical_rows_and_survives_a_killed_worker(tmp_path, dask_cluster):
    address, workers = dask_cluster
    gains = [0.3, 0.6, 0.9, 1.2, 1.5, 1.8, 2.1, 2.4]
    path = _sweep_file(tmp_path, gains)
    local = _run_cli(str(path), "--workers", "2", "--results-dir", str(tmp_path / "local"))
    remote = _run_cli(str(path), "--scheduler", address, "--results-dir", str(tmp_path / "rem"))
    local_rows = read_table(Path(local["folder"]) / "sweep.parquet")
    remote_rows = read_table(Path(remote["folder"]) / "sweep.parquet")
    assert _stable(local_rows) == _stable(remote_rows)
    # a worker killed mid-sweep: its points run again on the other one, none is lost
    slow = _sweep_file(tmp_path, [0.1, 0.12, 0.14, 0.16, 0.18, 0.2, 0.22, 0.24])
    sweep = subprocess.Popen(
        [str(BIN / "ilctrack"), "sweep", str(slow), "--scheduler", address, "--json"]
        + ["--results-dir", str(tmp_path / "killed")],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        _wait_for(lambda: list((tmp_path / "killed").glob("*/points/[!.]*.json")), 60, "a point")
        workers[0].send_signal(signal.SIGKILL)
        output, _ = sweep.communicate(timeout=120)
    finally:
        _stop(sweep)
    report = json.loads(output)
    assert report["points"] == 8 and sum(report["statuses"].values()) == 8
    assert "worker_died" not in report["statuses"] and "error" not in report["statuses"]


def test_killed_sweep_resumes_only_the_missing_points(tmp_path):
    # ~50 trials each, and enough of them that a kill after the first stored points lands
    # while most are still to run (points are batched per task: on an idle machine ten
    # points could all be stored before the first look)
    gains = [0.1 + 0.005 * i for i in range(40)]
    path = _sweep_file(tmp_path, gains)
    sweep = subprocess.Popen(
        [str(BIN / "ilctrack"), "sweep", str(path), "--workers", "2", "-q"]
        + ["--results-dir", str(tmp_path / "res")],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        _wait_for(lambda: len(list((tmp_path / "res").glob("*/points/[!.]*.json"))) >= 2, 90, "2")
        os.killpg(sweep.pid, signal.SIGKILL)  # the sweep and its local workers, at once
        sweep.wait(10)
    finally:
        _stop(sweep)
    (folder,) = (tmp_path / "res").iterdir()
    stored = {p.name for p in (folder / "points").glob("[!.]*.json")}
    assert 2 <= len(stored) < 40 and not (folder / "sweep.parquet").exists()
    report = _run_cli("--resume", str(folder), "--workers", "2")
    assert report["computed"] == 40 - len(stored) and report["reused"] == len(stored)
    assert len(list((folder / "points").glob("[!.]*.json"))) == 40
    assert len(read_table(folder)) == 40


def test_cli_refusals_are_one_line(tmp_path):
    path = _sweep_file(tmp_path, [1.0])
    cases = [
        (["sweep"], 2, "missing argument SWEEP.yaml"),
        (["sweep", str(path), "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], 2, "not with"),
        (["sweep", "--resume", str(tmp_path)], 2, "not a sweep folder"),
        (
            [
                "sweep",
                str(path),
                "-q",
                "--scheduler",
                "nonsense://x",
                "--results-dir",
                str(tmp_path),
            ],
            1,
            "--scheduler nonsense://x",
        ),
    ]
    for args, code, message in cases:
        result = CliRunner().invoke(app, args)
        assert result.exit_code == code, (args, result.output)
        assert result.output.count("\n") == 1 and message in result.output, result.output


def test_point_refused_by_a_numerical_check_is_an_invalid_row(tmp_path):
    """The schema passes on the client; the law's check on the built problem (ILC-QP
    needs an invertible G_nominal) refuses it on the worker: a row, not an error."""
    singular = "  nominal.B: [[[0, 0], [0, 0], [0, 0], [0, 1]]]\n"
    sweep = parse_sweep(_sweep_file(tmp_path, [1.0], singular).read_text(), "s")
    (task,) = tasks(sweep)
    assert task.config is not None
    row = run_point(task.config)
    assert row["status"] == "invalid_config" and "nominal" in row["message"], row


def test_a_point_whose_worker_died_is_a_row_and_a_resume_runs_it_again(tmp_path):
    """With no retries allowed, a point on a killed worker is a ``worker_died`` row (the
    sweep goes on); a resume computes exactly those points again."""
    import dask
    from distributed import LocalCluster

    from ilctrack.sweeps.run import run_sweep

    sweep = parse_sweep(_sweep_file(tmp_path, [0.1, 0.12, 0.14, 0.16]).read_text(), "s")
    folder = tmp_path / "sweep"
    killed = []

    with (
        dask.config.set({"distributed.scheduler.allowed-failures": 0}),
        LocalCluster(
            n_workers=2, threads_per_worker=1, host="127.0.0.1", dashboard_address="127.0.0.1:0"
        ) as cluster,
    ):

        def kill_workers(row, finished, total):
            if not killed:  # after the first point: both workers hold a running point
                for nanny in cluster.workers.values():
                    killed.append(nanny.process.pid)
                    os.kill(nanny.process.pid, signal.SIGKILL)

        first = run_sweep(
            sweep,
            folder,
            scheduler=cluster.scheduler_address,
            on_point=kill_workers,
            figures=False,
        )
        died = first.statuses.get("worker_died", 0)
        assert killed and died >= 1 and len(first.rows) == 4
        again = run_sweep(sweep, folder, scheduler=cluster.scheduler_address, figures=False)
    assert again.computed == died and "worker_died" not in again.statuses


def test_a_sweep_without_the_sweep_extra_is_one_line(tmp_path, monkeypatch):
    # distributed and pyarrow are the optional 'sweep' extra: without them, one line, exit 2
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "distributed" else real(name, *a),
    )
    from typer.testing import CliRunner

    from ilctrack.cli.app import app

    result = CliRunner().invoke(app, ["sweep", str(_sweep_file(tmp_path, [1.0]))])
    assert result.exit_code == 2
    assert result.output.strip() == (
        "error: sweep needs distributed, the 'sweep' extra: pip install 'ilctrack[sweep]'"
    )
