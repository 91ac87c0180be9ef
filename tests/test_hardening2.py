"""Hostile input to the config loader and to ``run --check`` (issue 7): each attack ends in
one line naming the file and the limit or the fault, or in a reported difference; never a
pass, a traceback, a hang, a memory blow-up or the exit code of a Ctrl-C.

The run folder attacked is a genuine one of configs/dc.yaml (about a second to make);
memory attacks run the real program in a subprocess under a 2 GB address-space limit.
"""

from __future__ import annotations

import copy
import dataclasses
import io
import json
import math
import os
import resource
import shutil
import struct
import subprocess
import sys
import threading
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.config import load
from ilctrack.config.load import ConfigError, apply_override, load_config, parse_yaml, read_yaml
from ilctrack.core import files
from ilctrack.core.textsafe import printable
from ilctrack.experiment.runner import run_experiment
from ilctrack.results.check import (
    MISSING,
    CorruptResult,
    NotAResultFolder,
    check_run,
    read_run_folder,
    validate_tolerances,
)

ROOT = Path(__file__).resolve().parents[1]
# experiment configs (a sweep file names a base config and is not one)
CONFIGS = sorted(p for p in (ROOT / "configs").glob("*.yaml") if not p.name.startswith("sweep_"))
cli = CliRunner()


def one_line(text: str) -> str:
    lines = text.strip().splitlines()
    assert len(lines) == 1, text
    assert "Traceback" not in text
    return lines[0]


def run_program(*args: str, cwd: Path, memory: int = 2 * 2**30, timeout: float = 120):
    """``python -m ilctrack ARGS`` (this worktree's code) under an address-space limit."""

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (memory, memory))

    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "ilctrack", *args],
        cwd=cwd,
        env=env,
        preexec_fn=limit,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


# --- a genuine run folder and its re-run --------------------------------------------------


@pytest.fixture(scope="module")
def genuine(tmp_path_factory) -> Path:
    results = tmp_path_factory.mktemp("genuine")
    made = cli.invoke(app, ["run", str(ROOT / "configs/dc.yaml"), "-q", "--results-dir", results])
    assert made.exit_code == 0, made.output
    (folder,) = results.iterdir()
    return folder


@pytest.fixture(scope="module")
def rerun(genuine):
    return run_experiment(load_config(genuine / "config.yaml"))


@pytest.fixture
def folder(genuine, tmp_path) -> Path:
    copied = tmp_path / "run"
    shutil.copytree(genuine, copied)
    return copied


@pytest.fixture
def recorded(genuine):
    """A fresh in-memory copy of what the genuine folder recorded."""
    run = read_run_folder(genuine)
    arrays = {name: array.copy() for name, array in run.arrays.items()}
    return dataclasses.replace(run, metrics=copy.deepcopy(run.metrics), arrays=arrays)


def keys(report) -> list[str]:
    return [d.key for d in report.differences]


def test_the_genuine_folder_passes(recorded, rerun):
    # what makes every "is a difference" below able to fail
    report = check_run(recorded, rerun)
    assert report.identical, report.differences


# --- 1. tampered values are differences, never matches --------------------------------------


def _set(path: str, value):
    def change(m: dict) -> None:
        *parents, last = path.split("/")
        node = m
        for part in parents:
            node = node[int(part)] if isinstance(node, list) else node[part]
        node[int(last) if isinstance(node, list) else last] = value

    return change


def _delete(path: str):
    def change(m: dict) -> None:
        *parents, last = path.split("/")
        node = m
        for part in parents:
            node = node[part]
        del node[last]

    return change


TAMPERED = {
    # id: (change to metrics.json, key of the difference, its detail or None)
    "Infinity": (_set("final_error", math.inf), "final_error", "non-finite number (Infinity)"),
    "-Infinity": (_set("error_history/0", -math.inf), "error_history[0]", "(-Infinity)"),
    "NaN": (_set("final_error_norms/2", math.nan), "final_error_norms.2", "number (NaN)"),
    "NaN where null": (_set("iterations", math.nan), "iterations", "recorded a number, re-run"),
    "bool for a bool-valued key": (_set("inputs_within_limits", 1), "inputs_within_limits", None),
    "bool for a number": (_set("N", True), "N", "recorded a boolean, re-run a number"),
    "string for a number": (_set("dt", "0.1"), "dt", "recorded a string, re-run a number"),
    "list for an object": (_set("final_error_norms", [0.4]), "final_error_norms", "a list"),
    "object for a list": (_set("error_history", {"0": 0.4}), "error_history", "an object"),
    "null for a number": (_set("max_abs_input", None), "max_abs_input", "recorded null"),
    "integer beyond floats": (_set("N", 10**400), "N", "integer beyond floats"),
    "float for a count": (_set("N", 100.0000001), "N", "rel. diff"),
    "missing key": (_delete("final_error"), "final_error", None),
    "missing nested key": (_delete("final_error_norms/rms"), "final_error_norms.rms", None),
    "extra key": (_set("zzz", 1), "zzz", None),
}


@pytest.mark.parametrize("case", list(TAMPERED))
def test_a_tampered_metric_is_a_difference(recorded, rerun, case):
    change, key, detail = TAMPERED[case]
    change(recorded.metrics)
    report = check_run(recorded, rerun, rtol=1e-3, atol=1e-6)
    assert not report.identical
    (found,) = [d for d in report.differences if d.key == key]
    if detail is not None:
        assert detail in found.detail, found
    if case == "missing key":
        assert found.recorded == MISSING and found.rerun == pytest.approx(0.4)


def test_infinity_in_the_file_fails_the_check_from_the_command_line(folder):
    path = folder / "metrics.json"
    text = path.read_text()
    value = json.loads(text)["final_error"]
    path.write_text(text.replace(f'"final_error": {value!r}', '"final_error": 1e999'))
    assert read_run_folder(folder).metrics["final_error"] == math.inf
    result = cli.invoke(app, ["run", "--check", str(folder), "-q"])
    assert result.exit_code == 1, result.output
    line = next(x for x in result.output.splitlines() if x.startswith("DIFFERENT"))
    assert line.startswith("DIFFERENT final_error: recorded Infinity, re-run 0.39")
    assert "(recorded a non-finite number (Infinity))" in line


def test_non_finite_array_values(recorded, rerun):
    recorded.arrays["y"][0, 5, 1] = np.inf
    report = check_run(recorded, rerun, rtol=1e-3, atol=1e-3)
    assert keys(report) == ["trials.npz:y[0,5,1]"]
    assert report.differences[0].recorded == math.inf
    assert "recorded non-finite number (Infinity)" in report.differences[0].detail

    recorded.arrays["y"][0, 5, 1] = np.nan
    assert keys(check_run(recorded, rerun)) == ["trials.npz:y[0,5,1]"]


def test_nan_matches_only_nan_at_the_same_place(recorded, rerun):
    # A diverged trial overflows to NaN; the same code re-run does so at the same samples.
    # (planned_y, the collocation plan, enters no metric.)
    planned = rerun.planned_outputs.copy()
    planned[7, 0] = np.nan
    diverged = dataclasses.replace(rerun, artifacts={**rerun.artifacts, "planned_y": planned})
    recorded.arrays["planned_y"][7, 0] = np.nan
    assert check_run(recorded, diverged).identical
    recorded.arrays["planned_y"][7, 0] = rerun.planned_outputs[7, 0]
    recorded.arrays["planned_y"][8, 0] = np.nan
    assert keys(check_run(recorded, diverged)) == ["trials.npz:planned_y[7,0]"]
    # inf matches only the same inf
    recorded.arrays["planned_y"][8, 0] = rerun.planned_outputs[8, 0]
    recorded.arrays["planned_y"][7, 0] = -np.inf
    assert keys(check_run(recorded, diverged)) == ["trials.npz:planned_y[7,0]"]


def test_arrays_of_other_types_are_differences_not_crashes(recorded, rerun):
    recorded.arrays["u"] = np.array(["a", "b"])
    recorded.arrays["reference"] = recorded.arrays["reference"].astype(bool)
    report = check_run(recorded, rerun)
    assert "trials.npz:u" in keys(report)
    assert any(k.startswith("trials.npz:reference[") for k in keys(report))


@pytest.mark.parametrize(
    "rtol,atol,expected",
    [
        (-1e-9, 0.0, "--rtol must be finite and non-negative, got -1e-09"),
        (math.nan, 0.0, "--rtol must be finite and non-negative, got NaN"),
        (math.inf, 0.0, "--rtol must be finite and non-negative, got Infinity"),
        (0.0, -math.inf, "--atol must be finite and non-negative, got -Infinity"),
        (0.0, math.nan, "--atol must be finite and non-negative, got NaN"),
    ],
)
def test_tolerances_must_be_finite_and_non_negative(recorded, rerun, rtol, atol, expected):
    with pytest.raises(ValueError) as info:
        validate_tolerances(rtol, atol)
    assert str(info.value) == expected
    recorded.metrics["final_error"] = 1e6  # an infinite rtol would have passed this
    with pytest.raises(ValueError, match="must be finite and non-negative"):
        check_run(recorded, rerun, rtol=rtol, atol=atol)
    validate_tolerances(0.0, 0)  # zero is a tolerance


# --- 2. corrupt result folders --------------------------------------------------------------


def npy_bytes(array: np.ndarray | None = None, header: dict | None = None, data: bytes = b""):
    """A .npy file of ``array``, or of a hand-made header followed by ``data``."""
    out = io.BytesIO()
    if header is None:
        np.save(out, array, allow_pickle=True)
    else:
        np.lib.format.write_array_header_1_0(out, header)
        out.write(data)
    return out.getvalue()


def write_zip(path: Path, members: dict[str, bytes], compression=zipfile.ZIP_STORED) -> None:
    with zipfile.ZipFile(path, "w", compression) as archive:
        for name, data in members.items():
            archive.writestr(name, data)


def _truncate_half(f: Path) -> None:
    data = (f / "trials.npz").read_bytes()
    (f / "trials.npz").write_bytes(data[: len(data) // 2])


def _break_crc(f: Path) -> None:
    path = f / "trials.npz"
    np.savez(path, **dict(np.load(path)))  # stored, not deflated: a flipped byte is data
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo("y.npy")
    data = bytearray(path.read_bytes())
    name_length, extra_length = struct.unpack("<HH", data[info.header_offset + 26 :][:4])
    start = info.header_offset + 30 + name_length + extra_length
    data[start + 500] ^= 0xFF
    path.write_bytes(bytes(data))


def _declare_4gb(f: Path) -> None:
    header = {"descr": "<f8", "fortran_order": False, "shape": (2**29,)}
    write_zip(f / "trials.npz", {"u.npy": npy_bytes(header=header, data=b"\0" * 64)})


def _short_data(f: Path) -> None:
    header = {"descr": "<f8", "fortran_order": False, "shape": (1000,)}
    write_zip(f / "trials.npz", {"u.npy": npy_bytes(header=header, data=b"\0" * 80)})


CORRUPT = {
    # id: (how to spoil the folder, the file, what the message says after "corrupt: FILE: ")
    "zero-byte npz": (lambda f: (f / "trials.npz").write_bytes(b""), "trials.npz", "not a rea"),
    "truncated npz": (_truncate_half, "trials.npz", "not a readable zip archive"),
    "CRC broken": (_break_crc, "trials.npz", "Bad CRC-32 for file 'y.npy'"),
    "a PNG named trials.npz": (
        lambda f: shutil.copy(f / "error.png", f / "trials.npz"),
        "trials.npz",
        "not a readable zip archive",
    ),
    "a .npy named trials.npz": (
        lambda f: (f / "trials.npz").write_bytes(npy_bytes(np.zeros(3))),
        "trials.npz",
        "not a readable zip archive",
    ),
    "4 GB declared": (_declare_4gb, "trials.npz", "its arrays declare 4 GB, more than the 512 MB"),
    "data shorter than declared": (_short_data, "trials.npz", "u.npy: ends after 80 of 8000"),
    "object array (a pickle)": (
        lambda f: write_zip(f / "trials.npz", {"u.npy": npy_bytes(np.array([{}, 1]))}),
        "trials.npz",
        "u.npy: holds object values, not plain numbers",
    ),
    "string array": (
        lambda f: write_zip(f / "trials.npz", {"u.npy": npy_bytes(np.array(["abc"]))}),
        "trials.npz",
        "u.npy: holds <U3 values",
    ),
    "a member that is no array": (
        lambda f: write_zip(f / "trials.npz", {"u.txt": b"hello"}),
        "trials.npz",
        "member 'u.txt' is not an array (.npy)",
    ),
    "thousands of members": (
        lambda f: write_zip(f / "trials.npz", {f"{i}.npy": b"" for i in range(5000)}),
        "trials.npz",
        "a zip of 5000 members",
    ),
    "200,000 [": (
        lambda f: (f / "metrics.json").write_text("[" * 200_000),
        "metrics.json",
        "nested too deeply",
    ),
    "huge metrics.json": (
        lambda f: os.truncate(f / "metrics.json", 40 * 2**20),
        "metrics.json",
        "too large: 40 MB, at most 32 MB",
    ),
    "not UTF-8": (
        lambda f: (f / "metrics.json").write_bytes(b'{"name": "\xff"}'),
        "metrics.json",
        "not UTF-8 text: byte 0xff at offset 10",
    ),
    "empty metrics.json": (
        lambda f: (f / "metrics.json").write_text(""),
        "metrics.json",
        "not JSON: line 1, column 1: Expecting value",
    ),
    "a list, not an object": (
        lambda f: (f / "metrics.json").write_text("[1, 2]"),
        "metrics.json",
        "not a JSON object but a list",
    ),
    "a key twice": (
        lambda f: (f / "metrics.json").write_text('{"final_error": 1e999, "final_error": 0.4}'),
        "metrics.json",
        "the key 'final_error' is given twice",
    ),
    "an integer of 5000 digits": (
        lambda f: (f / "metrics.json").write_text('{"N": ' + "9" * 5000 + "}"),
        "metrics.json",
        "integer string conversion",
    ),
}


@pytest.mark.parametrize("case", list(CORRUPT))
def test_a_corrupt_folder_is_one_line(folder, case):
    spoil, name, why = CORRUPT[case]
    spoil(folder)
    with pytest.raises(CorruptResult) as info:
        read_run_folder(folder)
    message = one_line(str(info.value))
    assert message.startswith(f"corrupt: {folder / name}: ") and why in message, message
    assert isinstance(info.value, NotAResultFolder)


def test_corrupt_folders_exit_2_from_the_program_never_130(folder, tmp_path):
    # np.load raised EOFError on a zero-byte trials.npz, which click takes for Ctrl-D
    (folder / "trials.npz").write_bytes(b"")
    done = run_program("run", "--check", str(folder), "-q", cwd=tmp_path)
    assert done.returncode == 2, (done.returncode, done.stderr)
    line = one_line(done.stderr)
    assert line.startswith(f"error: corrupt: {folder}/trials.npz: not a readable zip archive")


def test_a_4gb_array_is_refused_before_it_is_built(folder, tmp_path):
    _declare_4gb(folder)
    done = run_program("run", "--check", str(folder), "-q", cwd=tmp_path)
    assert done.returncode == 2, (done.returncode, done.stderr)
    assert "its arrays declare 4 GB" in one_line(done.stderr)


def test_wrong_types_in_a_readable_file_give_a_report(folder, rerun):
    path = folder / "metrics.json"
    data = json.loads(path.read_text())
    data.update(N="100", error_history={"a": [1, [2]]}, final_error_norms=None, dt=[0.1])
    path.write_text(json.dumps(data))
    report = check_run(read_run_folder(folder), rerun)
    assert {"N", "error_history", "final_error_norms", "dt"} <= set(keys(report))


# --- 3. sizes bounded before they are built -------------------------------------------------


def test_a_config_file_too_large_is_refused_by_its_size(tmp_path):
    path = tmp_path / "x.yaml"
    with open(path, "wb") as file:
        file.truncate(80 * 2**20)  # sparse: nothing is written
    with pytest.raises(ConfigError) as info:
        read_yaml(path)
    assert str(info.value) == f"{path}: too large: 80 MB, at most 64 MB"


@pytest.mark.parametrize("device", ["/dev/zero", "/dev/urandom"])
def test_a_device_that_never_ends(device):
    if not os.path.exists(device):
        pytest.skip(f"no {device}")
    with pytest.raises(ConfigError) as info:
        read_yaml(device)
    # a device is not a config file: refused before a byte is read (ilctrack.core.files)
    assert str(info.value).startswith(f"{device}: is a character device, not a config file")


def test_a_fifo_nobody_writes_to_does_not_hang(tmp_path, monkeypatch):
    monkeypatch.setattr(files, "READ_IDLE_TIMEOUT_S", 0.2)
    fifo = tmp_path / "x.yaml"
    os.mkfifo(fifo)
    with pytest.raises(ConfigError) as info:
        read_yaml(fifo)
    assert str(info.value) == f"{fifo}: nothing to read for 0.2 s (a FIFO no program writes to?)"


def test_a_fifo_with_a_writer_is_read(tmp_path):
    # `ilctrack validate <(sed ... configs/dc.yaml)` reads a pipe
    fifo = tmp_path / "x.yaml"
    os.mkfifo(fifo)
    text = (ROOT / "configs/dc.yaml").read_bytes()

    def write() -> None:
        with open(fifo, "wb") as file:
            file.write(text)

    writer = threading.Thread(target=write)
    writer.start()
    try:
        assert load_config(fifo).name == "dc"
    finally:
        writer.join(timeout=5)


def alias_bomb(rows: int) -> str:
    """A small config whose plant.A has ``rows`` aliased rows of ``rows`` zeros."""
    row = "[" + ", ".join(["0"] * rows) + "]"
    matrix = "[" + ", ".join(["*r"] * rows) + "]"
    return f"row: &r {row}\nname: x\ndt: 0.1\nduration: 1.0\nplant: {{A: {matrix}}}\n"


def test_an_alias_bomb_is_refused_by_its_count_under_2gb(tmp_path):
    path = tmp_path / "x.yaml"
    path.write_text(alias_bomb(10_000))  # 60 KB; expands to 10^8 values
    done = run_program("validate", str(path), cwd=tmp_path)
    assert done.returncode == 2, (done.returncode, done.stderr)
    assert one_line(done.stderr) == (
        f"error: {path}: expands to more than 5000000 values (YAML aliases?); at most 5000000"
    )


def test_values_are_counted_as_written_and_as_expanded(monkeypatch, tmp_path):
    monkeypatch.setattr(load, "MAX_VALUES", 1000)
    written = "a: [" + ", ".join(["1"] * 1000) + "]\n"
    with pytest.raises(ValueError, match="^holds more than 1000 values; at most 1000$"):
        parse_yaml(written)
    with pytest.raises(ValueError, match="^expands to more than 1000 values"):
        parse_yaml(alias_bomb(40))  # 41 rows of 40 as written, 1600 expanded
    assert len(parse_yaml(alias_bomb(30))["plant"]["A"]) == 30  # 930: within
    path = tmp_path / "x.yaml"
    path.write_text(written)
    result = cli.invoke(app, ["validate", str(path), "--set", "name=[&a [1, 2], *a]"])
    assert one_line(result.output) == f"error: {path}: holds more than 1000 values; at most 1000"


def test_an_alias_inside_what_it_names_is_refused(tmp_path):
    path = tmp_path / "x.yaml"
    path.write_text("name: x\nx0: &a [1, *a]\n")
    with pytest.raises(ConfigError) as info:
        read_yaml(path)
    assert str(info.value) == (
        f"{path}: invalid YAML: line 2, column 5: an alias inside the list or mapping it names"
    )


# --- 4. libyaml, with the rules of the pure-Python loader -----------------------------------


def test_the_c_parser_is_used():
    if not yaml.__with_libyaml__:
        pytest.skip("PyYAML without libyaml")
    assert issubclass(load._Loader, yaml.CSafeLoader)


class _Reference(yaml.SafeLoader):
    """PyYAML's own resolvers and constructors under ilctrack's resolver rules."""


_Reference.yaml_implicit_resolvers = load._PyLoader.yaml_implicit_resolvers


SCALARS = (
    "0 -0 +5 17 017 0o17 0x1F 0b101 1_000 1:30 190:20:30 1.5 -1.5e3 1e-9 1E5 +.5 .5 1. 00.5 "
    "1e 1e+ e5 1.2.3 + .inf -.Inf .nan 1e999 -1e999 2024-01-01 true No ~ null 12abc 1.5e3x"
).split()


@pytest.mark.parametrize("text", SCALARS)
def test_plain_numbers_read_as_the_full_resolver_reads_them(text):
    # the fast path for plain numbers in _ConfigRules must agree with PyYAML's loop
    expected = yaml.load(f"v: {text}", Loader=_Reference)["v"]  # noqa: S506
    got = parse_yaml(f"v: {text}")["v"]
    assert type(got) is type(expected) and repr(got) == repr(expected)


def test_rules_kept_by_the_c_loader():
    assert parse_yaml("a: 1e-9\nb: 2024-01-01\n") == {"a": 1e-9, "b": "2024-01-01"}
    base = "base: &b {tolerance: 0.5, norm: inf}\nc:\n  <<: *b\n  tolerance: 0.01\n"
    assert parse_yaml(base)["c"] == {"tolerance": 0.01, "norm": "inf"}
    with pytest.raises(yaml.YAMLError, match=r"duplicate key 'b' \(first given on line 1\)"):
        parse_yaml("b: 1\nc: 2\nb: 3\n")


def test_errors_of_a_large_file_name_line_and_column(tmp_path):
    # beyond the size the pure-Python parser re-reads, libyaml's own message
    filler = "# " + "x" * 78 + "\n"
    body = filler * (load._REPARSE_LIMIT // len(filler) + 1)
    line = body.count("\n") + 1
    path = tmp_path / "x.yaml"
    for tail, expected in [
        ("a: [1\n", f"line {line + 1}, column 1: did not find expected ',' or ']'"),
        ("a: é\x01\n", f"line {line}, column 5: character #x0001 is not allowed"),
        ("a: " + "[" * 2000 + "\n", f"line {line}, column 1003: nested too deeply"),
    ]:
        path.write_text(body + tail)
        with pytest.raises(ConfigError) as info:
            read_yaml(path)
        assert str(info.value) == f"{path}: invalid YAML: {expected}"


# --- 5. --set fills what the file leaves to the schema's defaults ---------------------------

A4 = [[0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 0.5]]


# The --set examples of docs/usage.md are written for the paper's plant (4 states as a matrix,
# three collocation waypoints): every shipped config of that plant takes them; the servo and
# the kind: ode configs (pendulum, arm, vehicle) have others. Chosen by content, not by name.
def _paper_plant(path: Path) -> bool:
    data = yaml.safe_load(path.read_text())
    plant = data.get("plant") or {}
    waypoints = (data.get("collocation") or {}).get("waypoints") or []
    return "A" in plant and len(plant["A"]) == 4 and len(waypoints) >= 3


PAPER_PLANT_CONFIGS = [p for p in CONFIGS if _paper_plant(p)]


@pytest.mark.parametrize("config", PAPER_PLANT_CONFIGS, ids=lambda p: p.name)
def test_the_readme_examples_work_on_every_shipped_config(config):
    cfg = load_config(
        config,
        [
            "controller.tolerance=1e-4",
            "collocation.waypoints.2.position=[1, -1]",
            f"plant.A={A4}",
        ],
    )
    assert cfg.controller.tolerance == 1e-4
    assert cfg.plant.A == A4
    default = load_config(config).collocation.waypoints
    assert cfg.collocation.waypoints[2].position == [1.0, -1.0]
    assert cfg.collocation.waypoints[:2] == default[:2]
    assert cfg.collocation.waypoints[2].fraction == default[2].fraction


def test_the_set_examples_are_the_documented_ones():
    from tests.conftest import page_with

    text = page_with("`--set KEY=VALUE` on every command")  # docs/usage.md
    for example in (
        "`--set controller.tolerance=1e-4`",
        "`--set collocation.waypoints.2.position='[1, -1]'`",
        "`--set 'plant.A=[[...]]'`",
    ):
        assert example in text, example
    assert "configs/mpc.yaml --set controller.horizon=40" in page_with("## A short tour")


def test_the_readme_horizon_example():
    assert (
        load_config(ROOT / "configs/mpc.yaml", ["controller.horizon=40"]).controller.horizon == 40
    )


def test_defaults_are_filled_through_unions_and_tuples():
    data = yaml.safe_load((ROOT / "configs/mpc.yaml").read_text())
    del data["reference"], data["input_limits"]
    apply_override(data, "reference.center.0=0.5")  # the default reference: paper_circle
    apply_override(data, "input_limits.1=3")
    cfg = load.validate(data, "test")
    assert cfg.reference.kind == "paper_circle" and cfg.reference.center == (0.5, 0.0)
    assert cfg.input_limits == (-5.0, 3.0)


@pytest.mark.parametrize(
    "override,expected",
    [
        (
            "collocation.waypoints.5.position=[1, 1]",
            "collocation.waypoints is a list of 3; '5' is not one of its indices (0 to 2)",
        ),
        (
            "controller.Q.0.0=1",
            "controller.Q is a value (10.0), not a mapping or a list, so it has no '0'",
        ),
    ],
)
def test_override_errors_keep_their_messages(override, expected):
    with pytest.raises(ConfigError) as info:
        load_config(ROOT / "configs/mpc.yaml", [override])
    assert str(info.value) == f"{ROOT / 'configs/mpc.yaml'}: --set {override}: {expected}"


# --- 6. terminal escapes ---------------------------------------------------------------------


def test_printable_escapes_every_control_and_bidi_character():
    assert printable("a\tb\nc\rd") == "a\\tb\\nc\\rd"
    assert printable("\x1b[2J\x00\x7f\x9b") == "\\x1b[2J\\x00\\x7f\\x9b"
    assert printable("abc\u202edef\u2066\u2069") == "abc\\u202edef\\u2066\\u2069"
    assert printable("x\u2028y\udcff") == "x\\u2028y\\udcff"
    kept = "plain ASCII, é, π, 日本, a\\b, \u200b"
    assert printable(kept) == kept
    for code in [*range(0x20), 0x7F, *range(0x80, 0xA0), *range(0x202A, 0x202F)]:
        assert printable(chr(code)).isprintable(), hex(code)


def test_escapes_in_a_config_reach_no_terminal(tmp_path):
    path = tmp_path / "bad\x1b[2J\u202e.yaml"
    data = yaml.safe_load((ROOT / "configs/dc.yaml").read_text())
    data["\x1b[2J\u202e"] = 1
    path.write_text(yaml.safe_dump(data))
    for extra, expected in [
        ((), "bad\\x1b[2J\\u202e.yaml: \\x1b[2J\\u202e: unknown key"),
        (("--set", "name=a\x1b]0;x\x07"), "line 1, column 2: character #x001b is not allowed"),
        (("--set", "zzz=1", "--set", 'name="\\e]0;x\\a"'), "bad\\x1b[2J\\u202e.yaml: "),
    ]:
        result = cli.invoke(app, ["validate", str(path), *extra])
        line = one_line(result.output)
        assert result.exit_code == 2
        assert all(c not in line for c in "\x1b\u202e\x07"), line
        assert expected in line, line
    clean = tmp_path / "clean.yaml"
    shutil.copy(ROOT / "configs/dc.yaml", clean)
    result = cli.invoke(app, ["validate", str(clean), "--set", 'name="\\e]0;x\\a"'])
    assert one_line(result.output) == (
        f"error: {clean}: name: may hold only letters, digits, '_', '.' and '-' (it names the "
        "result folder), got '\\x1b]0;x\\x07' (set by --set name=\"\\e]0;x\\a\")"
    )


def test_escapes_in_a_result_folder_reach_no_terminal(recorded, rerun, tmp_path):
    recorded.metrics["\x1b[2J"] = {"\u202e": 1}
    report = check_run(recorded, rerun)
    assert keys(report) == ["\\x1b[2J"]
    recorded.metrics["final_error_norms"]["\x9b31m"] = 1
    assert "final_error_norms.\\x9b31m" in keys(check_run(recorded, rerun))
    with pytest.raises(NotAResultFolder) as info:
        read_run_folder(tmp_path / "no\x1b[2Jsuch")
    assert str(info.value) == f"{tmp_path}/no\\x1b[2Jsuch: no such folder"
