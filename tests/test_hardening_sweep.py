"""Attacks on sweeps, compare, export and figure (issue 22, classes 4, 6, 9, 10, 11, 13):
each must end in one line naming the file or field and the problem, exit 2 (exit 1 for
a cluster that cannot be used), no traceback, and no file it did not make overwritten.

Sweeps whose every point is refused by the schema (a negative tolerance) need no Dask
cluster: their rows are made on the client, so the store, the manifest and the resume
are tested here in milliseconds. The tests that start Dask are marked slow."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import socket
import threading
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.config.load import ConfigError
from ilctrack.paper.configs import paper_config
from ilctrack.sweeps import spec as sweep_spec
from ilctrack.sweeps.spec import (
    MAX_POINTS,
    CorruptPoint,
    PointStore,
    count_points,
    parse_sweep,
    row_hash,
)

runner = CliRunner()


def _base(tmp_path: Path, **top) -> Path:
    data = paper_config("ilc_qp")
    data.update(duration=3.0, **top)
    data["controller"]["init"] = "zeros"
    path = tmp_path / "base.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _write_sweep(tmp_path: Path, axes: str, extra: str = "", name: str = "s.yaml") -> Path:
    path = tmp_path / name
    path.write_text(f"base: {_base(tmp_path)}\naxes:\n{axes}\n{extra}")
    return path


def _one_line(result, code: int, *needles: str) -> str:
    """The CLI's output is one line, exit ``code``, no traceback, holding ``needles``."""
    text = result.output
    assert result.exit_code == code, (result.exit_code, text, result.exception)
    assert "Traceback" not in text and text.count("\n") == 1, text
    for needle in needles:
        assert needle in text, (needle, text)
    return text


# --- the sweep file: refused up front ------------------------------------------------------

# (axes and extra lines, what the one line must say)
REFUSED = [
    # a misspelt axis key, with did-you-mean against the schema's dotted keys
    (
        "  controller.tolerence: [0.1, 0.2]",
        "controller.tolerence: unknown key; did you mean 'controller.tolerance'",
    ),
    (
        "  controler.tolerance: [0.1]",
        "controler.tolerance: unknown key; did you mean 'controller.tolerance'",
    ),
    ("  plant.AA: [[[0]]]", "plant.AA: unknown key; did you mean 'plant.A'"),
    ("  duraton: [1.0, 2.0]", "duraton: unknown key; did you mean 'duration'"),
    ("  controller.kpp: [1]\n  controller.kind: [ilc_pd, ilc_qp]", "controller.kpp: unknown key"),
    # non-finite axis values (a resume of such a sweep failed for good)
    ("  plant.A.0.1: [.nan, 1.0]", "plant.A.0.1: a value is NaN or infinite"),
    ("  plant.A.0.1: [1.0, .inf]", "plant.A.0.1: a value is NaN or infinite"),
    ("  plant.A.0.1: [1.0, -.inf]", "plant.A.0.1: a value is NaN or infinite"),
    ("  plant.A.0: [[0, .nan, 0, 0]]", "plant.A.0: a value is NaN or infinite"),
    ("  plant.A.0.1: {choice: [1.0, .nan]}\nrandom: {draws: 2}", "plant.A.0.1: a choice is NaN"),
    ("  plant.A.0.1: {linspace: [0, .inf, 3]}", "plant.A.0.1: linspace must be"),
    ("  plant.A.0.1: {logspace: [0, 400, 3]}", "plant.A.0.1: makes a value that is not finite"),
    ("  plant.A.0.1: {uniform: [-1e308, 1e308]}\nrandom: {draws: 2}", "uniform's span"),
    ("  plant.A.0.1: {normal: [1e308, 1e308]}\nrandom: {draws: 50}", "not finite"),
    # grids and draws above the limit, counted before any value is made
    ("  plant.A.0.1: {linspace: [0, 1, 1e9]}", "the grid has 1000000000 points"),
    ("  seed: {range: [0, 1000000000]}", "the grid has 1000000000 points"),
    (
        "  plant.A.0.1: {linspace: [0, 1, 1000]}\n  seed: {range: [0, 1000]}",
        "the grid has 1000 x 1000 = 1000000 points",
    ),
    ("  plant.A.0.1: {uniform: [0, 1]}\nrandom: {draws: 1000000000}", "random.draws is 1000000000"),
    # names that cannot name a folder
    ("  seed: [1]\nname: a/b", "name: 'a/b' names a path"),
    ("  seed: [1]\nname: ../up", "name: '../up' names a path"),
    ("  seed: [1]\nname: .hidden", "starts with a dot"),
    ('  seed: [1]\nname: "a\\x1b[2Jb"', "holds a control character"),
    ('  seed: [1]\nname: ""', "name: must be 1 to"),
]


@pytest.mark.parametrize(("axes", "message"), REFUSED)
def test_a_bad_sweep_file_is_refused_in_one_line(tmp_path, axes, message, monkeypatch):
    path = _write_sweep(tmp_path, axes)
    with pytest.raises(ConfigError, match="^" + str(path).replace(".", r"\.")):
        parse_sweep(path.read_text(), str(path))
    result = runner.invoke(app, ["sweep", str(path), "--results-dir", str(tmp_path / "res")])
    text = _one_line(result, 2, message)
    assert "\x1b" not in text
    assert not (tmp_path / "res").exists() or not any((tmp_path / "res").iterdir())


def test_the_point_count_is_refused_before_a_value_is_made(tmp_path, monkeypatch):
    """No grid value is computed nor any draw made for a sweep above the limit."""

    def never(*args, **kwargs):
        raise AssertionError("a value was made before the count was checked")

    monkeypatch.setattr(sweep_spec, "_grid_values", never)
    monkeypatch.setattr(sweep_spec, "_draw", never)
    for axes in (
        "  plant.A.0.1: {linspace: [0, 1, 400]}\n  seed: {range: [0, 400]}",
        "  plant.A.0.1: {uniform: [0, 1]}\nrandom: {draws: 100001}",
    ):
        path = _write_sweep(tmp_path, axes)
        with pytest.raises(ConfigError, match="at most 100000 points"):
            parse_sweep(path.read_text(), str(path))


@pytest.mark.parametrize(
    "axes",
    [
        "  plant.A.0.1: {linspace: [0.1, 2.5, 7]}\n  seed: {range: [3, 8]}",
        "  plant.A.0.1: [0.5, 1.5]\n  plant.A.2.3: {same_as: plant.A.0.1}\n  seed: [1, 2, 3]",
        "  plant.A.0.1: {logspace: [-1, 0, 4]}\n  controller.kind: [ilc_qp, ilc_lqr, mpc]",
    ],
)
def test_the_count_is_the_number_of_points_made(tmp_path, axes):
    """count_points (from the specs alone) against the points parse_sweep makes."""
    sweep = parse_sweep(_write_sweep(tmp_path, axes).read_text(), "s")
    kinds = {
        k: sweep_spec._parse_axis(k, v, yaml.safe_load(f"a:\n{axes}")["a"])
        for k, v in yaml.safe_load(f"a:\n{axes}")["a"].items()
    }
    assert count_points(kinds, 0) == len(sweep.points)
    assert len({json.dumps(p, sort_keys=True) for p in sweep.points}) == len(sweep.points)


def test_a_key_of_one_law_on_a_law_axis_is_accepted(tmp_path):
    """controller.kd is ilc_pd's; with ilc_qp beside it, those points are rows, not a
    refused file."""
    sweep = parse_sweep(
        _write_sweep(
            tmp_path, "  controller.kind: [ilc_pd, ilc_qp]\n  controller.kd: [1.0]"
        ).read_text(),
        "s",
    )
    assert len(sweep.points) == 2
    assert MAX_POINTS == 100_000


# --- the store and the resume, on sweeps of refused points (no cluster) ------------------


def _refused_sweep(tmp_path: Path, values=(-1, -2, -3), name="s.yaml") -> Path:
    return _write_sweep(tmp_path, f"  controller.tolerance: {json.dumps(list(values))}", name=name)


def _sweep(*args) -> dict:
    result = runner.invoke(app, ["sweep", *args, "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def _first_folder(tmp_path: Path) -> Path:
    path = _refused_sweep(tmp_path)
    report = _sweep(str(path), "--results-dir", str(tmp_path / "res"))
    assert report["statuses"] == {"invalid_config": 3} and report["computed"] == 0
    return Path(report["folder"])


@pytest.mark.slow
def test_a_stored_row_records_its_hash_and_version(tmp_path):
    folder = _first_folder(tmp_path)
    import ilctrack

    for path in (folder / "points").glob("*.json"):
        row = json.loads(path.read_text())
        assert row["row_sha256"] == row_hash(row) and row["key"] == path.stem
        assert row["ilctrack_version"] == ilctrack.__version__
    table = json.loads(
        json.dumps(__import__("ilctrack.sweeps.table").sweeps.table.read_table(folder))
    )
    assert all("row_sha256" not in r and r["ilctrack_version"] for r in table)
    # a resume of the same sweep reuses every row
    again = _sweep("--resume", str(folder))
    assert again["reused"] == 3 and again["computed"] == 0


TAMPERED = [
    (lambda row: {**row, "message": "edited"}, "edited since it was stored"),
    (lambda row: {**row, "status": "converged"}, "edited since it was stored"),
    (lambda row: {k: v for k, v in row.items() if k != "row_sha256"}, "no row_sha256"),
    (lambda row: {**row, "key": "0" * 64}, "its key is not its file name"),
    (lambda row: [row], "a JSON list, not a row"),
    (lambda row: {}, "an empty object, not a row"),
    (lambda row: None, "a JSON NoneType, not a row"),
    (lambda row: 3, "a JSON int, not a row"),
]


@pytest.mark.parametrize(("tamper", "message"), TAMPERED)
def test_an_edited_point_is_refused_on_resume(tmp_path, tamper, message):
    folder = _first_folder(tmp_path)
    path = sorted((folder / "points").glob("*.json"))[0]
    path.write_text(json.dumps(tamper(json.loads(path.read_text()))))
    before = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    result = runner.invoke(app, ["sweep", "--resume", str(folder), "-q"])
    _one_line(result, 2, path.name, message, "delete the file to compute the point again")
    assert {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()} == before


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"\x00\xff\xfe binary \x89PNG", "not JSON text"),
        (b'{"key": "x", "status": "conv', "not JSON text"),
        (b"", "not JSON text"),
        (b"[" * 100_000, "not JSON text"),
        (b" " * (2 << 20), "too large: 2 MB, at most 1 MB"),
    ],
)
def test_a_corrupt_point_file_is_refused_on_resume(tmp_path, content, message):
    folder = _first_folder(tmp_path)
    path = sorted((folder / "points").glob("*.json"))[0]
    path.write_bytes(content)
    _one_line(runner.invoke(app, ["sweep", "--resume", str(folder), "-q"]), 2, path.name, message)


def test_a_fifo_point_does_not_hang(tmp_path):
    folder = _first_folder(tmp_path)
    path = sorted((folder / "points").glob("*.json"))[0]
    path.unlink()
    os.mkfifo(path)
    with pytest.raises(CorruptPoint, match="not a regular file"):
        PointStore(folder).get(path.stem)


@pytest.mark.slow
def test_a_resume_with_another_sweep_file_is_refused_and_changes_nothing(tmp_path):
    folder = _first_folder(tmp_path)
    before = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    other = tmp_path / "b"
    other.mkdir()
    for values in ([-1, -2], [-1, -2, -3, -4, -5], [-5, -6, -7]):
        b = _refused_sweep(other, values, name="b.yaml")
        result = runner.invoke(app, ["sweep", str(b), "--resume", str(folder), "-q"])
        _one_line(result, 2, "the folder holds another sweep")
    assert {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()} == before
    # the same sweep in another layout (a comment, flow style, another file name) is the same
    same = tmp_path / "same.yaml"
    same.write_text(
        f"# the same points\nbase: {tmp_path / 'base.yaml'}\nname: s\n"
        "axes: {controller.tolerance: [-1, -2, -3]}\n"
    )
    assert _sweep(str(same), "--resume", str(folder))["reused"] == 3


@pytest.mark.parametrize(
    ("content", "message"),
    [(b"\xff\x00", "not JSON text"), (b"[1, 2]", "no list of points"), (b"{}", "no list")],
)
def test_a_corrupt_manifest_is_refused(tmp_path, content, message):
    folder = _first_folder(tmp_path)
    (folder / "manifest.json").write_bytes(content)
    result = runner.invoke(app, ["sweep", "--resume", str(folder), "-q"])
    _one_line(result, 2, "manifest.json", message)


@pytest.mark.slow
def test_a_resume_that_mixes_versions_says_so(tmp_path):
    folder = _first_folder(tmp_path)
    store = PointStore(folder)
    path = sorted(store.folder.glob("*.json"))[0]
    row = store.get(path.stem)
    store.put({**row, "ilctrack_version": "0.0.1"})  # as an older ilctrack stored it
    result = runner.invoke(app, ["sweep", "--resume", str(folder), "-q"])
    assert result.exit_code == 0, result.output
    assert "different ilctrack versions: 0.0.1 (1 points)" in result.stderr
    assert "(2 points)" in result.stderr and result.stderr.count("\n") == 1
    summary = (folder / "summary.md").read_text()
    assert "different ilctrack versions: 0.0.1 (1 points)" in summary
    # one version: no note
    store.put({**row})
    result = runner.invoke(app, ["sweep", "--resume", str(folder), "-q"])
    assert result.exit_code == 0 and result.stderr == ""
    assert "different ilctrack versions" not in (folder / "summary.md").read_text()


def test_ctrl_c_after_the_table_says_the_table_is_written(tmp_path, monkeypatch, capsys):
    """The whole program (main(), which adds "no result written" to an interrupt no
    command reported): a Ctrl-C while the figures are drawn."""
    import sys

    import ilctrack.sweeps.plots
    from ilctrack.cli.app import _REPORTED, main

    path = _refused_sweep(tmp_path)

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ilctrack.sweeps.plots, "plot_criterion_vs_reality", interrupt)
    monkeypatch.setattr(
        sys, "argv", ["ilctrack", "sweep", str(path), "--results-dir", str(tmp_path / "r"), "-q"]
    )
    _REPORTED.clear()
    with pytest.raises(SystemExit) as exit_:
        main()
    assert exit_.value.code == 130
    err = capsys.readouterr().err
    assert "every point and the table are written" in err
    assert "no result written" not in err and err.count("\n") == 1
    (folder,) = (tmp_path / "r").iterdir()
    assert (folder / "sweep.parquet").exists()


def test_ctrl_c_before_the_table_says_no_table(tmp_path, monkeypatch, capsys):
    import sys

    from ilctrack.cli.app import _REPORTED, main
    from ilctrack.sweeps import table

    path = _refused_sweep(tmp_path)

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(table, "write_parquet", interrupt)
    monkeypatch.setattr(
        sys, "argv", ["ilctrack", "sweep", str(path), "--results-dir", str(tmp_path / "r"), "-q"]
    )
    _REPORTED.clear()
    with pytest.raises(SystemExit) as exit_:
        main()
    assert exit_.value.code == 130
    err = capsys.readouterr().err
    assert "finished points are kept" in err and "no table written" in err
    assert err.count("\n") == 1


# --- Dask: schedulers that are not, clusters that do not start -----------------------------


class _Server:
    """A TCP server on 127.0.0.1 that accepts and then says nothing, sends garbage, or
    answers as an HTTP server would."""

    def __init__(self, mode: str) -> None:
        self.mode = mode
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen()
        self.address = f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"
        self.stop = threading.Event()
        self.conns: list[socket.socket] = []
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        self.sock.settimeout(0.2)
        while not self.stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            self.conns.append(conn)
            try:
                if self.mode == "garbage":
                    conn.sendall(b"\xff" * 64 + bytes(range(256)) * 4)
                elif self.mode == "http":
                    conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")
                elif self.mode == "huge":  # a frame header declaring 2**60 bytes
                    conn.sendall((1).to_bytes(8, "little") + (2**60).to_bytes(8, "little"))
            except OSError:
                pass

    def close(self) -> None:
        self.stop.set()
        for conn in self.conns:
            conn.close()
        self.sock.close()


@pytest.mark.parametrize(
    ("mode", "message"),
    [
        ("silent", "no Dask handshake within 1 s"),
        ("garbage", "does not answer as a Dask scheduler"),
        ("http", "does not answer as a Dask scheduler"),
        ("huge", "does not answer as a Dask scheduler"),
    ],
)
def test_a_scheduler_that_is_not_one_is_one_line(mode, message):
    from ilctrack.sweeps.run import SchedulerUnreachable, probe_scheduler

    server = _Server(mode)
    try:
        with pytest.raises(SchedulerUnreachable, match=message):
            probe_scheduler(server.address, timeout=1.0)
    finally:
        server.close()


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["silent", "garbage", "http"])
def test_sweep_on_a_false_scheduler_exits_1_in_one_line(tmp_path, mode, monkeypatch):
    from ilctrack.sweeps import run

    monkeypatch.setattr(run, "CONNECT_TIMEOUT_S", 1.0)
    server = _Server(mode)
    try:
        path = _write_sweep(tmp_path, "  plant.A.0.1: [0.5]")
        result = runner.invoke(
            app,
            [
                "sweep",
                str(path),
                "-q",
                "--scheduler",
                server.address,
                "--results-dir",
                str(tmp_path / "r"),
            ],
        )
        _one_line(result, 1, f"--scheduler {server.address}")
    finally:
        server.close()
    assert not (tmp_path / "r").exists() or not any((tmp_path / "r").iterdir())


@pytest.mark.slow
def test_a_scheduler_without_workers_is_refused_after_the_wait(tmp_path):
    from distributed import LocalCluster

    path = _write_sweep(tmp_path, "  plant.A.0.1: [0.5]")
    with LocalCluster(n_workers=0, host="127.0.0.1", dashboard_address="127.0.0.1:0") as cluster:
        result = runner.invoke(
            app,
            [
                "sweep",
                str(path),
                "-q",
                "--scheduler",
                cluster.scheduler_address,
                "--worker-timeout",
                "1",
                "--results-dir",
                str(tmp_path / "r"),
            ],
        )
    _one_line(result, 1, "no worker joined within 1 s")


def test_a_local_cluster_that_fails_to_start_is_retried_then_one_line(tmp_path, monkeypatch):
    import distributed

    from ilctrack.sweeps import run

    starts = []

    def failing(**kwargs):
        starts.append(kwargs)
        raise RuntimeError("Nanny failed to start.")

    monkeypatch.setattr(distributed, "LocalCluster", failing)
    with pytest.raises(run.ClusterFailed, match=r"did not start \(2 tries\): Nanny failed"):
        run._start_local_cluster(2)
    assert len(starts) == run.LOCAL_CLUSTER_STARTS == 2
    # once: the second start is the cluster
    starts.clear()
    sentinel = object()

    def once(**kwargs):
        starts.append(kwargs)
        if len(starts) == 1:
            raise RuntimeError("Nanny failed to start.")
        return sentinel

    monkeypatch.setattr(distributed, "LocalCluster", once)
    assert run._start_local_cluster(2) is sentinel and len(starts) == 2
    # through the CLI: exit 1, one line, and the new folder removed
    monkeypatch.setattr(distributed, "LocalCluster", failing)
    path = _write_sweep(tmp_path, "  plant.A.0.1: [0.5]")
    result = runner.invoke(app, ["sweep", str(path), "-q", "--results-dir", str(tmp_path / "r")])
    _one_line(result, 1, "the local Dask cluster did not start")
    assert not any((tmp_path / "r").iterdir())


def test_ctrl_c_while_the_local_cluster_starts(tmp_path, monkeypatch):
    import distributed

    def interrupted(**kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(distributed, "LocalCluster", interrupted)
    path = _write_sweep(tmp_path, "  plant.A.0.1: [0.5]")
    result = runner.invoke(app, ["sweep", str(path), "-q", "--results-dir", str(tmp_path / "r")])
    _one_line(result, 130, "interrupted: finished points are kept")


@pytest.mark.parametrize(
    ("points", "workers", "size"), [(4, 2, 1), (40, 2, 5), (40, 1, 10), (200, 2, 16), (3, 8, 1)]
)
def test_batch_size(points, workers, size):
    from ilctrack.sweeps.run import MAX_POINTS_PER_TASK, TASKS_PER_WORKER, batch_size

    assert batch_size(points, workers) == size
    assert size == max(
        1, min(MAX_POINTS_PER_TASK, math.ceil(points / (TASKS_PER_WORKER * workers)))
    )


# --- compare on sweep tables ------------------------------------------------------------------


def _table(tmp_path: Path) -> Path:
    return _first_folder(tmp_path) / "sweep.csv"


def _compare(*paths) -> object:
    return runner.invoke(app, ["compare", *map(str, paths), "-q"])


def test_compare_refuses_a_table_without_the_sweep_columns(tmp_path):
    for text, missing in (
        ("key\nabc\n", "name, controller, status"),
        ("final_error\n0.1\n", "key, name"),
        ("key,name,controller,status,iterations,plant_trials,final_error,tolerance\n", "norm"),
    ):
        path = tmp_path / "sweep.csv"
        path.write_text(text)
        _one_line(_compare(path), 2, str(path), "not a sweep table: no column", missing)


@pytest.mark.slow
def test_compare_refuses_unreadable_tables(tmp_path):
    good = _table(tmp_path)
    header, *lines = good.read_text().splitlines()
    columns = header.split(",")
    cases = []
    binary = tmp_path / "bin" / "sweep.csv"
    cases.append((binary, b"\x89PNG\r\n\x1a\n\xff\xfe\x00", "not UTF-8 text"))
    nul = tmp_path / "nul" / "sweep.csv"
    cases.append((nul, (header + "\n" + lines[0].replace(",", ",\x00", 1) + "\n").encode(), "NUL"))
    garbage = tmp_path / "garbage" / "sweep.parquet"
    cases.append((garbage, b"PAR1" + os.urandom(200) + b"PAR1", "not a readable parquet table"))
    cases.append(
        (
            tmp_path / "trunc" / "sweep.parquet",
            (good.parent / "sweep.parquet").read_bytes()[:-40],
            "not a readable parquet",
        )
    )
    ragged = tmp_path / "ragged" / "sweep.csv"
    cases.append((ragged, (header + "\n" + lines[0] + ",extra\n").encode(), "line 2 has"))
    for column, value, what in (
        ("final_error", "abc", "a finite number"),
        ("final_error", "nan", "a finite number"),
        ("tolerance", "1e999", "a finite number"),
        ("iterations", "3.5", "an integer"),
        ("plant_trials", "many", "an integer"),
    ):
        cells = next(csv.reader([lines[0]]))
        cells[columns.index(column)] = value
        path = tmp_path / f"cell-{column}-{value}" / "sweep.csv"
        line = io.StringIO()
        csv.writer(line).writerow(cells)
        cases.append(
            (
                path,
                (header + "\n" + line.getvalue()).encode(),
                f"column {column}: {value!r} is not {what}",
            )
        )
    for path, content, message in cases:
        path.parent.mkdir()
        path.write_bytes(content)
        _one_line(_compare(path), 2, str(path), message)


def test_compare_of_a_fifo_table_does_not_hang(tmp_path):
    path = tmp_path / "sweep.csv"
    os.mkfifo(path)
    _one_line(_compare(path), 2, "not a regular file")


@pytest.mark.slow
def test_compare_shows_a_tables_text_escaped(tmp_path, monkeypatch):
    """A label holding a terminal escape, a carriage return and rich markup: printed as
    visible text, never obeyed."""
    import pyarrow.parquet as pq

    folder = _first_folder(tmp_path)
    table = pq.read_table(folder / "sweep.parquet").to_pylist()
    for row in table:
        row["label"] = "\x1b[2J[bold red]evil[/]\rX\u202e"
    from ilctrack.sweeps.table import write_parquet

    write_parquet(table, folder / "sweep.parquet")
    monkeypatch.setenv("COLUMNS", "400")  # one line a row: no cell folded
    result = runner.invoke(app, ["compare", str(folder)])
    assert result.exit_code == 0, result.output
    assert (
        "\x1b" not in result.output and "\r" not in result.output and "\u202e" not in result.output
    )
    # shown, not obeyed: the escapes as text, the markup as text (rich would eat "[/]")
    assert "\\x1b" in result.output and "evil[/]" in result.output and "\\u202e" in result.output


# --- export ------------------------------------------------------------------------------------


def _run_folder(tmp_path: Path, monkeypatch=None, long: bool = False, **top) -> Path:
    """A finished run of the paper's ILC-QP setup (N = 30); ``long``: as a long run,
    keeping only the first and the last trial."""
    import ilctrack
    import ilctrack.experiment.build as build
    from ilctrack.results.run_folder import write_run

    if long:
        monkeypatch.setattr(build, "FULL_HISTORY_BYTES", 0)
    data = paper_config("ilc_qp")
    data.update(duration=3.0, **top)
    data["controller"].update(init="zeros", tolerance=1e-9, max_iterations=17)
    result = ilctrack.run(ilctrack.load_config(data))
    return write_run(result, tmp_path / "runs")


@pytest.mark.slow
def test_export_names_the_kept_trials_of_a_long_run_by_their_number(tmp_path, monkeypatch):
    folder = _run_folder(tmp_path, monkeypatch, long=True)
    metrics = json.loads((folder / "metrics.json").read_text())
    K = metrics["trials"]
    assert K > 2 and np.load(folder / "trials.npz")["u"].shape[0] == 2
    result = runner.invoke(app, ["export", str(folder), "-q"])
    assert result.exit_code == 0, result.output
    names = sorted(p.name for p in (folder / "csv").iterdir())
    assert names == ["trial-000.csv", f"trial-{K - 1:03d}.csv"]
    # the last file's error is the last trial's, as metrics.json has it (another way)
    table = np.loadtxt(folder / "csv" / f"trial-{K - 1:03d}.csv", delimiter=",", skiprows=1)
    y, r = table[:, 4:6], table[:, 6:8]
    norm = metrics.get("norm", "inf")
    error = np.max(np.abs(r - y)) if norm in ("inf", None) else None
    if error is not None:
        assert math.isclose(error, metrics["error_history"][-1], rel_tol=1e-9)


@pytest.mark.slow
def test_export_refuses_trials_that_disagree_with_the_config(tmp_path):
    folder = _run_folder(tmp_path)
    arrays = dict(np.load(folder / "trials.npz"))
    K, N, m = arrays["u"].shape
    cases = [
        (
            {**arrays, "u": np.zeros((K, N, m + 1))},
            "holds 3 inputs a sample, but config.yaml's signals.inputs names 2",
        ),
        ({**arrays, "y": np.zeros((K, N, 3))}, "reference is"),
        ({**arrays, "u": np.zeros((K - 1, N, m))}, "u is"),
        (
            {**arrays, "u": arrays["u"][:1], "y": arrays["y"][:1]},
            f"holds 1 trials, but metrics.json says {K}",
        ),
        (
            {
                **arrays,
                "u": np.zeros((300000, 0, 2)),
                "y": np.zeros((300000, 0, 2)),
                "reference": np.zeros((0, 2)),
            },
            "nothing to export",
        ),
        ({**arrays, "u": arrays["u"][0]}, "must be (trials, samples, signals)"),
        ({k: v for k, v in arrays.items() if k != "reference"}, "no array 'reference'"),
        ({**arrays, "t_u": arrays["t_u"][:-1]}, "t_u is"),
    ]
    for tampered, message in cases:
        np.savez(folder / "trials.npz", **tampered)
        result = runner.invoke(app, ["export", str(folder), "-q"])
        _one_line(result, 2, message)
        assert not (folder / "csv").exists()


@pytest.mark.slow
@pytest.mark.parametrize(
    "content", [b"", b"PK\x03\x04garbage", os.urandom(300), b"\x93NUMPY garbage"]
)
def test_export_of_a_corrupt_trials_file_is_one_line(tmp_path, content):
    folder = _run_folder(tmp_path)
    (folder / "trials.npz").write_bytes(content)
    _one_line(runner.invoke(app, ["export", str(folder), "-q"]), 2, "trials.npz")


@pytest.mark.slow
def test_ctrl_c_in_export_leaves_no_folder_that_looks_complete(tmp_path, monkeypatch):
    import ilctrack.results.export as export

    folder = _run_folder(tmp_path)
    calls = []
    real = export.trial_csv

    def interrupt_at_the_third(cfg, arrays, k):
        calls.append(k)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(cfg, arrays, k)

    monkeypatch.setattr(export, "trial_csv", interrupt_at_the_third)
    result = runner.invoke(app, ["export", str(folder)])
    assert result.exit_code == 130 and "no result written" in result.output
    assert sorted(p.name for p in folder.iterdir() if "csv" in p.name) == []
    # an earlier export is kept as it was through an interrupted one
    monkeypatch.setattr(export, "trial_csv", real)
    assert runner.invoke(app, ["export", str(folder), "-q"]).exit_code == 0
    before = {p.name: p.read_bytes() for p in (folder / "csv").iterdir()}
    calls.clear()
    monkeypatch.setattr(export, "trial_csv", interrupt_at_the_third)
    assert runner.invoke(app, ["export", str(folder), "-q"]).exit_code == 130
    assert {p.name: p.read_bytes() for p in (folder / "csv").iterdir()} == before
    assert sorted(p.name for p in folder.iterdir() if "csv" in p.name) == ["csv"]


@pytest.mark.slow
def test_export_never_overwrites_a_folder_it_did_not_make(tmp_path):
    folder = _run_folder(tmp_path)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    _one_line(
        runner.invoke(app, ["export", str(folder), "--out", str(mine), "-q"]),
        2,
        "is not an earlier export",
    )
    assert (mine / "notes.txt").read_text() == "keep me" and len(list(mine.iterdir())) == 1
    afile = tmp_path / "afile"
    afile.write_text("x")
    _one_line(
        runner.invoke(app, ["export", str(folder), "--out", str(afile), "-q"]),
        2,
        "is not an earlier export",
    )
    assert afile.read_text() == "x"


# --- figure and the csv reference --------------------------------------------------------------


@pytest.mark.slow
def test_figure_never_overwrites_a_side_file_it_did_not_write(tmp_path):
    keep = tmp_path / "keep.json"
    keep.write_text('{"mine": true}')
    config = str(Path(__file__).parent.parent / "configs" / "ilc_qp.yaml")
    result = runner.invoke(
        app, ["figure", "fig5", config, "--out", str(tmp_path / "keep.png"), "-q"]
    )
    _one_line(result, 2, "keep.json exists and is not a file a figure wrote")
    assert keep.read_text() == '{"mine": true}' and not (tmp_path / "keep.png").exists()
    # its own side file is replaced: a second figure over the first
    out = tmp_path / "fig\x1b[2J.png"
    for _ in range(2):
        result = runner.invoke(app, ["figure", "fig5", config, "--out", str(out)])
        assert result.exit_code == 0, result.output
        assert "\x1b" not in result.output and "fig\\x1b[2J.png" in result.output


def test_a_csv_reference_over_an_overflowing_time_span_is_refused(tmp_path):
    from ilctrack.core.reference import read_csv_reference

    for first, last in ((-1e308, 1e308), (-1.7e308, 1e308), (0.0, 1.7976931348623157e308)):
        path = tmp_path / "ref.csv"
        path.write_text(f"t,x,y\n{first!r},1,2\n{last!r},3,4\n")
        if math.isfinite(last - first):
            continue  # representable: interpolation is exact arithmetic, no refusal needed
        with pytest.raises(ValueError, match="too far apart to interpolate"):
            read_csv_reference(str(path), 10, 0.1, 2, True)
    # a wide but finite span interpolates: the midpoint of (-1e300, 1) and (1e300, 3) is 2
    path.write_text("t,x,y\n-1e300,1,2\n1e300,3,4\n")
    np.testing.assert_allclose(read_csv_reference(str(path), 3, 0.1, 2, True), [[2, 3]] * 3)


def test_a_batch_of_points_gives_the_rows_of_each_point_alone(tmp_path):
    """run_points (one Dask task a batch) against run_point of each config on its own:
    the same rows, bit for bit but the wall time, in order."""
    from ilctrack.sweeps.spec import run_point, run_points, tasks

    sweep = parse_sweep(_write_sweep(tmp_path, "  plant.A.0.1: [0.7, 1.3]").read_text(), "s")
    configs = [t.config for t in tasks(sweep)]
    batch = run_points(configs)
    alone = [run_point(c) for c in configs]

    def stable(row):
        return {k: v for k, v in row.items() if k != "wall_time_s"}

    assert [stable(r) for r in batch] == [stable(r) for r in alone]
    assert batch[0]["final_error"] != batch[1]["final_error"]  # two points, not one twice
