"""Issue 22, the config / API / file-reading classes (items 5, 7, 8, 9, 12, 13, 14): each
attack, and variants of it, ends in one line naming the file or the field and exit code 2
(or the documented code), never a traceback, a hang or a memory blow-up; and what a
config or an API call runs is what its result says ran.

Every number a test compares is derived a second way: the API's run of a changed config
against a run of the same config loaded afresh, a transfer function's counted states
against its realisation, an exported trial count against the run's own trials.
"""

from __future__ import annotations

import copy
import os
import subprocess
import sys
import threading
import time
import typing
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from pydantic import BaseModel
from typer.testing import CliRunner

import ilctrack
from ilctrack.cli.app import app
from ilctrack.config.experiment import ExperimentConfig, TransferFunction
from ilctrack.config.load import ConfigError, kind_tag, load_config
from ilctrack.core import files
from ilctrack.core.files import UnreadableFile, read_bytes, read_npz, read_text
from ilctrack.core.protocol import load_state, save_state

ROOT = Path(__file__).resolve().parents[1]
cli = CliRunner()


def one_line(text: str) -> str:
    lines = text.strip().splitlines()
    assert len(lines) == 1, text
    assert "Traceback" not in text
    return lines[0]


def small(kind: str = "ilc_qp", **changes) -> dict:
    """A quick config: the paper's plant over 2 s (N = 20), at most 3 trials."""
    data = yaml.safe_load((ROOT / f"configs/{kind}.yaml").read_text())
    if data.get("reference", {}).get("kind") not in ("samples", "csv"):
        data["duration"] = 2.0  # a sampled reference fixes N
    data["input_limits"] = None  # ILC from zeros over 2 s asks for large inputs
    data.pop("collocation", None)
    if "init" in data["controller"] or kind.startswith("ilc"):
        data["controller"]["init"] = "zeros"
    if "max_iterations" in data["controller"] or kind.startswith("ilc"):
        data["controller"]["max_iterations"] = 2
    data.update(changes)
    return data


def write_config(tmp_path: Path, data: dict, name: str = "x.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def program(*args: str, cwd: Path, memory: int | None = None, timeout: float = 120, **kw):
    """``python -m ilctrack ARGS`` in a subprocess, optionally under an address-space limit."""

    def limit() -> None:
        if memory is not None:
            import resource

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
        **kw,
    )


# --- 8. one bounded reader ----------------------------------------------------------------


def test_a_regular_file_is_read_whole_up_to_its_limit(tmp_path):
    data = np.random.default_rng(7).bytes(10_000)
    path = tmp_path / "f.bin"
    path.write_bytes(data)
    assert read_bytes(path, limit=10_000) == data  # exactly the limit: read
    with pytest.raises(UnreadableFile) as info:
        read_bytes(path, limit=9_999)
    assert str(info.value).startswith(f"{path}: too large: ")


def test_dev_zero_is_refused_before_a_byte_is_read():
    with pytest.raises(UnreadableFile) as info:
        read_bytes("/dev/zero", limit=2**30, what="reference CSV")
    assert str(info.value) == (
        "/dev/zero: is a character device, not a reference CSV (a regular file or a pipe)"
    )


def test_a_sparse_file_past_the_limit_is_refused_by_its_size(tmp_path):
    path = tmp_path / "sparse.csv"
    with open(path, "wb") as file:
        file.truncate(2 * 2**30)  # 2 GB, nothing on disk
    with pytest.raises(UnreadableFile) as info:
        read_bytes(path, limit=64 * 2**20)
    assert str(info.value) == f"{path}: too large: 2 GB, at most 64 MB"


def test_a_fifo_with_no_writer_ends_at_the_deadline(tmp_path, monkeypatch):
    monkeypatch.setattr(files, "READ_IDLE_TIMEOUT_S", 30.0)  # the deadline comes first
    fifo = tmp_path / "in.csv"
    os.mkfifo(fifo)
    with pytest.raises(UnreadableFile) as info:
        read_bytes(fifo, limit=2**20, deadline_s=0.5)
    assert str(info.value) == f"{fifo}: not read within 0.5 s (0 bytes came)"


def test_a_slow_writer_is_cut_off_by_the_overall_deadline(tmp_path):
    # each byte comes well within the idle timeout, so only an overall deadline ends it
    read_end, write_end = os.pipe()
    stop = threading.Event()

    def trickle() -> None:
        while not stop.is_set():
            try:
                os.write(write_end, b"x")
            except OSError:
                return
            time.sleep(0.05)

    writer = threading.Thread(target=trickle, daemon=True)
    writer.start()
    try:
        with pytest.raises(UnreadableFile) as info:
            read_bytes(f"/dev/fd/{read_end}", limit=2**20, deadline_s=1.0)
    finally:
        stop.set()
        writer.join(timeout=2)
        os.close(write_end)
        os.close(read_end)
    assert "not read within 1 s" in str(info.value)


def test_a_config_fed_slowly_through_stdin_ends(tmp_path):
    # the real program, reading /dev/stdin from a writer that never stops
    code = (
        "import sys; import ilctrack.core.files as f; f.DEADLINE_S = 1.5; "
        "from ilctrack.cli.app import main; sys.argv = ['ilctrack', 'validate', '/dev/stdin']; "
        "main()"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-c", code],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=tmp_path,
        env=env,
    )
    start = time.monotonic()
    try:
        while proc.poll() is None and time.monotonic() - start < 60:
            try:
                proc.stdin.write(b"#\n")
                proc.stdin.flush()
            except BrokenPipeError:
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            proc.kill()
    _, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 2, stderr
    assert one_line(stderr.decode()).startswith("error: /dev/stdin: not read within 1.5 s")


def test_a_fifo_with_a_writer_is_read_whole(tmp_path):
    fifo = tmp_path / "ref.csv"
    os.mkfifo(fifo)
    text = "t,a\n" + "".join(f"{k},{k * k}\n" for k in range(1000))

    def write() -> None:
        with open(fifo, "w") as file:
            file.write(text)

    writer = threading.Thread(target=write)
    writer.start()
    try:
        assert read_text(fifo, limit=2**20) == text
    finally:
        writer.join(timeout=5)


def test_text_that_is_not_utf8_names_its_line(tmp_path):
    path = tmp_path / "r.csv"
    path.write_bytes(b"t,x\n0.1,\xff\n")
    with pytest.raises(UnreadableFile, match=r"not UTF-8 text: line 2, column 5: byte 0xff"):
        read_text(path, limit=100)


# Every file a config makes ilctrack read, and how: (what to put in the config).
def _reference(path: Path) -> dict:
    return {"reference": {"kind": "csv", "path": str(path)}}


def _disturbance(path: Path) -> dict:
    return {"disturbance": {"repeating": {"at": "input", "kind": "samples", "file": str(path)}}}


CONFIG_FILES = {
    "reference": (_reference, "reference.path"),
    "disturbance": (_disturbance, "disturbance.repeating.file"),
}


def _sparse(tmp_path: Path) -> Path:
    path = tmp_path / "sparse.csv"
    with open(path, "wb") as file:
        file.truncate(2 * 2**30)
    return path


def _fifo(tmp_path: Path) -> Path:
    path = tmp_path / "fifo.csv"
    os.mkfifo(path)
    return path


# a side file is a regular file: a device or a FIFO is refused before a byte is read
ATTACKS = {
    "/dev/zero": (lambda tmp_path: Path("/dev/zero"), "not a regular file"),
    "sparse 2 GB": (_sparse, "too large: 2 GB, at most 256 MB"),
    "FIFO, no writer": (_fifo, "not a regular file"),
    "a directory": (lambda tmp_path: tmp_path, "is a directory, not a CSV file"),
}


@pytest.mark.parametrize("attack", list(ATTACKS))
@pytest.mark.parametrize("side", list(CONFIG_FILES))
def test_every_side_file_of_a_config_is_read_within_bounds(tmp_path, monkeypatch, side, attack):
    monkeypatch.setattr(files, "DEADLINE_S", 0.5)
    make, why = ATTACKS[attack]
    path = make(tmp_path)
    section, field = CONFIG_FILES[side]
    config = write_config(tmp_path, small(**section(path)))
    done = cli.invoke(app, ["validate", str(config)])
    assert done.exit_code == 2, done.output
    line = one_line(done.output)
    assert line.startswith(f"error: {config}: {field}: ") and why in line, line


@pytest.mark.parametrize("attack", ["/dev/zero", "sparse 2 GB", "FIFO, no writer"])
def test_a_config_file_itself_is_read_within_bounds(tmp_path, monkeypatch, attack):
    monkeypatch.setattr(files, "DEADLINE_S", 0.5)
    path = ATTACKS[attack][0](tmp_path)
    done = cli.invoke(app, ["validate", str(path)])
    assert done.exit_code == 2, done.output
    line = one_line(done.output)
    assert line.startswith(f"error: {path}: "), line
    assert any(w in line for w in ("character device", "too large", "not read within")), line


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory) -> Path:
    results = tmp_path_factory.mktemp("runs")
    config = write_config(results, small())
    done = cli.invoke(app, ["run", str(config), "-q", "--results-dir", str(results / "out")])
    assert done.exit_code == 0, done.output
    (folder,) = (results / "out").iterdir()
    return folder


@pytest.fixture
def folder(run_folder, tmp_path) -> Path:
    import shutil

    copied = tmp_path / "run"
    shutil.copytree(run_folder, copied)
    return copied


@pytest.mark.parametrize("name", ["metrics.json", "trials.npz"])
@pytest.mark.parametrize("command", [["run", "--check"], ["export"]])
@pytest.mark.parametrize("attack", ["sparse 2 GB", "FIFO, no writer"])
def test_result_files_are_read_within_bounds(folder, monkeypatch, name, command, attack):
    monkeypatch.setattr(files, "DEADLINE_S", 0.5)
    target = folder / name
    target.unlink()
    if attack == "FIFO, no writer":
        os.mkfifo(target)  # a result folder holds regular files: refused before it is opened
        why, where = f"not a result folder (no {name})", folder
    else:
        with open(target, "wb") as file:
            file.truncate(2 * 2**30)
        why, where = "too large: 2 GB", target
    done = cli.invoke(app, [*command, str(folder)])
    assert done.exit_code == 2, done.output
    line = one_line(done.output)
    assert str(where) in line and why in line, line
    assert not (folder / "csv").exists()


# --- 9. declared sizes bounded before allocation ------------------------------------------


def _npz_declaring(path: Path, name: str, shape: tuple, data: bytes) -> None:
    import io

    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f8", "fortran_order": False, "shape": shape}
    )
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr(f"{name}.npy", header.getvalue() + data)


def test_a_small_state_file_declaring_gigabytes_is_refused_by_its_header(tmp_path):
    path = tmp_path / "state-001.npz"
    _npz_declaring(path, "value:u", (400_000_000,), b"\0" * (3 * 2**20))  # 3.2 GB declared
    assert path.stat().st_size < 4 * 2**20
    with pytest.raises(UnreadableFile) as info:
        load_state(path)
    assert str(info.value) == f"{path}: its arrays declare 3 GB, more than the 512 MB it may hold"


def test_a_state_round_trips_through_the_bounded_reader(tmp_path):
    rng = np.random.default_rng(11)
    state = {"u": rng.normal(size=(37, 3)), "step": np.float64(0.25), "last": None}
    save_state(tmp_path / "s.npz", state)
    back = load_state(tmp_path / "s.npz")
    assert set(back) == set(state) and back["last"] is None
    np.testing.assert_array_equal(back["u"], state["u"])
    assert float(back["step"]) == 0.25
    # and read_npz agrees with numpy's own reader, member by member
    with np.load(tmp_path / "s.npz", allow_pickle=False) as data:
        ours = read_npz(tmp_path / "s.npz", limit=2**20)
        assert sorted(ours) == sorted(data.files)
        for key in data.files:
            np.testing.assert_array_equal(ours[key], data[key])


def test_a_930_byte_trials_npz_cannot_make_export_write_300000_files(folder):
    # empty trials: zero bytes of data, 300,000 of them declared
    with zipfile.ZipFile(folder / "trials.npz", "w") as archive:
        for name in ("u", "y"):
            import io

            header = io.BytesIO()
            np.lib.format.write_array_header_1_0(
                header, {"descr": "<f8", "fortran_order": False, "shape": (300_000, 0, 2)}
            )
            archive.writestr(f"{name}.npy", header.getvalue())
        buf = io.BytesIO()
        np.save(buf, np.zeros((20, 2)))
        archive.writestr("reference.npy", buf.getvalue())
    assert (folder / "trials.npz").stat().st_size < 2000
    done = cli.invoke(app, ["export", str(folder)])
    assert done.exit_code == 2, done.output
    line = one_line(done.output)
    assert "trials.npz" in line and "300000 trials of 0 samples" in line, line
    assert not (folder / "csv").exists()


def test_export_refuses_more_trials_than_its_config_can_run(folder):
    arrays = dict(np.load(folder / "trials.npz"))
    K = arrays["u"].shape[0]
    max_trials = 3  # small(): max_iterations 2, so trial 0 and two updates
    assert K <= max_trials
    arrays["u"] = np.repeat(arrays["u"][:1], max_trials + 1, axis=0)
    arrays["y"] = np.repeat(arrays["y"][:1], max_trials + 1, axis=0)
    np.savez_compressed(folder / "trials.npz", **arrays)
    done = cli.invoke(app, ["export", str(folder)])
    assert done.exit_code == 2, done.output
    line = one_line(done.output)
    assert f"holds {max_trials + 1} trials" in line and f"{max_trials} were run" in line, line
    assert not (folder / "csv").exists()


def test_export_of_a_genuine_folder_writes_one_file_per_kept_trial(folder):
    done = cli.invoke(app, ["export", str(folder), "-q"])
    assert done.exit_code == 0, done.output
    arrays = np.load(folder / "trials.npz")
    written = sorted((folder / "csv").iterdir())
    assert len(written) == arrays["u"].shape[0]
    back = np.loadtxt(written[-1], delimiter=",", skiprows=1)
    np.testing.assert_array_equal(back[:, 1:3], arrays["u"][-1])


def _tf_of_degree(degree: int, outputs: int = 1, inputs: int = 1) -> dict:
    den = [1.0] + [0.5] * degree
    if outputs == inputs == 1:
        return {"kind": "tf", "num": [1.0], "den": den}
    return {
        "kind": "tf",
        "num": [[[1.0] for _ in range(inputs)] for _ in range(outputs)],
        "den": [[den for _ in range(inputs)] for _ in range(outputs)],
    }


@pytest.mark.parametrize(
    "model, states",
    [
        (_tf_of_degree(30_000), 30_000),  # SISO: tf2ss would allocate 30000^2 doubles (7 GB)
        (_tf_of_degree(60, outputs=3, inputs=3), 540),  # MIMO: 9 channels of 60 poles
        (_tf_of_degree(251, outputs=1, inputs=2), 502),  # just past the limit
    ],
)
def test_a_transfer_function_is_counted_before_it_is_realised(model, states):
    with pytest.raises(ConfigError) as info:
        ilctrack.load_config(
            {
                "name": "tf",
                "dt": 0.1,
                "duration": 1.0,
                "nominal": model,
                "plant": model,
                "reference": {"kind": "samples", "values": [[0.0] * _outputs(model)] * 10},
                "controller": {"kind": "mpc"},
                "input_limits": None,
            }
        )
    assert f"the realisation has {states} states" in str(info.value)
    assert str(info.value).startswith("config: plant.den: ")


def _outputs(model: dict) -> int:
    return 1 if isinstance(model["num"][0], float) else len(model["num"])


def test_the_counted_states_are_those_of_the_realisation():
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(100):
        p, m = rng.integers(1, 4, size=2)
        num = [
            [list(rng.choice([0.0, 1.0, -2.0], size=rng.integers(1, 3))) for _ in range(m)]
            for _ in range(p)
        ]
        den = [
            [
                [0.0] * int(rng.integers(0, 2))
                + [1.0]
                + list(rng.uniform(-2, 2, rng.integers(2, 6)))
                for _ in range(m)
            ]
            for _ in range(p)
        ]
        try:
            tf = TransferFunction(kind="tf", num=num, den=den)
        except ValueError:
            continue  # not strictly proper
        assert tf.nstates == len(tf.state_space()[0])
        checked += 1
    assert checked > 30


def test_a_validate_refuses_a_huge_run_before_it_builds_the_reference(tmp_path):
    # N = 10^6 samples of 100 outputs: the waypoint reference alone is 800 MB (its build
    # peaked at 2.5 GB); the trial history bound refuses it from the sizes, first
    p = 100
    C = [[1.0] for _ in range(p)]
    model = {"A": [[0.0]], "B": [[1.0]], "C": C}
    data = {
        "name": "big",
        "dt": 0.001,
        "duration": 1000.0,
        "plant": model,
        "nominal": model,
        "reference": {"kind": "waypoints", "points": [[0.0] * p, [1.0] * p]},
        "input_limits": None,
        "controller": {"kind": "mpc", "horizon": 2},
    }
    config = write_config(tmp_path, data)
    done = program("validate", str(config), cwd=tmp_path, memory=1536 * 2**20)
    assert done.returncode == 2, done.stderr
    assert "would keep 3.0 GB of trial history; at most 2 GB" in one_line(done.stderr)


# --- 12. validate says valid, then the run crashes ----------------------------------------


def _validate_and_run(tmp_path: Path, data: dict) -> tuple[int, str, int | None, str]:
    config = write_config(tmp_path, data)
    checked = cli.invoke(app, ["validate", str(config), "-q"])
    if checked.exit_code != 0:
        return checked.exit_code, checked.output, None, ""
    ran = cli.invoke(app, ["run", str(config), "-q", "--results-dir", str(tmp_path / "r")])
    return 0, "", ran.exit_code, ran.output + (repr(ran.exception) if ran.exception else "")


@pytest.mark.parametrize(
    "changes",
    [
        {"seed": -1},
        {"seed": -(2**70)},
        {"seed": 2**64},
    ],
    ids=str,
)
def test_a_seed_numpy_cannot_take_is_refused(tmp_path, changes):
    code, output, _, _ = _validate_and_run(tmp_path, small(**changes))
    assert code == 2
    assert one_line(output).startswith(f"error: {tmp_path / 'x.yaml'}: seed: ")


def test_the_largest_seed_runs(tmp_path):
    data = small(seed=2**64 - 1, disturbance={"measurement_noise": {"sigma": 0.01}})
    code, _, ran, output = _validate_and_run(tmp_path, data)
    assert (code, ran) == (0, 0), output


@pytest.mark.parametrize(
    "cutoff, order, dt",
    [(1e-300, 2, 0.1), (1e-12, 4, 0.1), (1e-6, 2, 0.1), (1e-4, 8, 0.05), (1e-3, 10, 0.1)],
)
def test_a_q_filter_is_valid_only_if_it_runs(tmp_path, cutoff, order, dt):
    data = small(dt=dt, duration=8.0)
    data["controller"]["q_filter"] = {"cutoff_hz": cutoff, "order": order}
    code, output, ran, ran_output = _validate_and_run(tmp_path, data)
    if code == 0:  # then the run must finish
        assert ran == 0, ran_output
    else:
        assert code == 2
        line = one_line(output)
        assert f"{tmp_path / 'x.yaml'}: controller.q_filter." in line, line


def test_a_q_filter_that_validates_passes_a_constant_as_the_check_says(tmp_path):
    from ilctrack.core.filters import QFilter
    from ilctrack.experiment.build import FILTER_DC_TOLERANCE

    # a range of cutoffs: those validate accepts pass a constant within the tolerance,
    # measured here directly; those it refuses do not
    data = small(duration=4.0)
    N = 40
    for cutoff in (1e-7, 1e-5, 1e-3, 0.01, 0.1, 1.0, 4.0):
        data["controller"]["q_filter"] = {"cutoff_hz": cutoff, "order": 4}
        try:
            ilctrack.load_config(data)
            accepted = True
        except ConfigError:
            accepted = False
        with np.errstate(all="ignore"):
            try:
                out = QFilter(cutoff, 4, 0.1, "even").apply(np.ones((N, 1)))
                worst = float(np.max(np.abs(out - 1)))
            except (np.linalg.LinAlgError, ValueError):
                worst = np.inf
        assert accepted == (worst <= FILTER_DC_TOLERANCE), (cutoff, worst)


@pytest.mark.parametrize("inner", ["mpc", "mpc_offset_free"])
@pytest.mark.parametrize("command", ["validate", "run", "check-contraction"])
def test_mpc_ilc_with_an_inner_mpc_that_cannot_be_built_is_one_line(tmp_path, inner, command):
    data = small("mpc_ilc")
    data["controller"]["mpc"] = {"kind": inner, "Q": 0.0, "R": 0.0}
    config = write_config(tmp_path, data)
    done = cli.invoke(
        app,
        [
            command,
            str(config),
            "-q",
            *(["--results-dir", str(tmp_path / "r")] if command == "run" else []),
        ],
    )
    assert done.exit_code == 2, done.output
    line = one_line(done.output)
    assert line.startswith(f"error: {config}: controller: ") and "cannot be built" in line, line


def test_the_api_says_so_too(tmp_path):
    data = small("mpc_ilc")
    data["controller"]["mpc"] = {"kind": "mpc", "Q": 0.0, "R": 0.0}
    with pytest.raises(ConfigError, match=r"^config: controller: .*cannot be built"):
        ilctrack.load_config(data)


def _nested(depth: int, leaf: typing.Any = 1, container=dict) -> typing.Any:
    value = leaf
    for _ in range(depth):
        value = {"a": value} if container is dict else [value]
    return value


@pytest.mark.parametrize(
    "data",
    [
        {"name": "x", "plant": _nested(100_000)},
        {"name": "x", "plant": {"A": _nested(100_000, container=list)}},
        _nested(100_000),
    ],
    ids=["mapping", "list", "top"],
)
def test_deeply_nested_data_is_a_config_error(data):
    with pytest.raises(ConfigError, match=r"^config: nested more than 64 levels deep"):
        ilctrack.load_config(data)


def test_a_mapping_that_contains_itself_is_a_config_error():
    data = {"name": "x", "dt": 0.1}
    data["plant"] = data
    with pytest.raises(ConfigError, match=r"^config: nested more than 64 levels deep"):
        ilctrack.load_config(data)


# --- 5. the API runs the config it reports ------------------------------------------------


def test_a_config_changed_in_place_runs_as_it_reads(tmp_path):
    config = write_config(tmp_path, small())
    cfg = ilctrack.load_config(config)
    before = ilctrack.run(cfg)
    cfg.plant.A[0][1] = 2.5
    after = ilctrack.run(cfg)
    # the other way: the same change as an override, loaded afresh
    fresh = ilctrack.run(ilctrack.load_config(config, overrides=["plant.A.0.1=2.5"]))
    assert after.config.plant.A[0][1] == 2.5
    assert after.error_history == fresh.error_history
    assert after.error_history != before.error_history
    np.testing.assert_array_equal(after.outputs, fresh.outputs)
    report = ilctrack.check_contraction(cfg)
    assert (
        report.paper.norm_2
        == ilctrack.check_contraction(
            ilctrack.load_config(config, overrides=["plant.A.0.1=2.5"])
        ).paper.norm_2
    )


def test_an_invalid_change_or_copy_is_a_config_error(tmp_path):
    cfg = ilctrack.load_config(write_config(tmp_path, small()))
    for bad, field in (
        (cfg.model_copy(update={"dt": -1.0}), "dt"),
        (cfg.model_copy(update={"duration": 0.15}), "duration"),
    ):
        for call in (ilctrack.run, ilctrack.check_contraction, lambda c: ilctrack.compare([c])):
            with pytest.raises(ConfigError, match=rf"^config(s\[0\])?: {field}: "):
                call(bad)
    changed = ilctrack.load_config(write_config(tmp_path, small()))
    changed.plant.A[0][1] = "fast"
    with pytest.raises(ConfigError, match=r"^config: plant.A.0.1: input should be a valid number"):
        ilctrack.run(changed)
    changed = ilctrack.load_config(write_config(tmp_path, small()))
    changed.plant.B.append([1.0, 0.0])
    with pytest.raises(ConfigError, match=r"^config: plant.B: must have nstates = 4 rows"):
        ilctrack.run(changed)


def test_the_api_takes_configs_only(tmp_path):
    with pytest.raises(TypeError, match="must be an ExperimentConfig"):
        ilctrack.run({"name": "x"})
    with pytest.raises(TypeError, match="configs: must be a list of configs"):
        ilctrack.compare("configs/mpc.yaml")


# --- 7. a finished run is kept when plotting fails ----------------------------------------


@pytest.mark.parametrize("name", ["$\\foo$", "$x", "a $\\alpha$ b", "\\$", "$$"])
def test_a_dollar_in_a_signal_name_is_drawn_as_text(tmp_path, name):
    from matplotlib.figure import Figure

    data = small(signals={"outputs": [{"name": name}, {"name": "y", "unit": "$m"}]})
    config = write_config(tmp_path, data)
    done = cli.invoke(app, ["run", str(config), "-q", "--results-dir", str(tmp_path / "r")])
    assert done.exit_code == 0, done.output
    (folder,) = (tmp_path / "r").iterdir()
    assert {"trajectory.png", "error.png", "inputs.png", "metrics.json"} <= {
        p.name for p in folder.iterdir()
    }
    if name == "$\\foo$":  # the attack is real: drawn as mathtext, this label fails
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        fig = Figure()
        fig.add_subplot().set_ylabel(name)
        with pytest.raises(ValueError):
            FigureCanvasAgg(fig).draw()


def test_a_plot_that_fails_keeps_the_result(tmp_path, monkeypatch):
    import ilctrack.plots.runs as runs

    def broken(result, folder):
        (folder / "trajectory.png").write_bytes(b"half")
        raise RuntimeError("no font\nsecond line")

    monkeypatch.setattr(runs, "save_run_figures", broken)
    config = write_config(tmp_path, small())
    done = cli.invoke(app, ["run", str(config), "-q", "--results-dir", str(tmp_path / "r")])
    assert done.exit_code == 0, done.output
    line = one_line(done.output)
    assert line == (
        "warning: the plots could not be drawn (RuntimeError: no font); the result was "
        "written without them"
    )
    (folder,) = (tmp_path / "r").iterdir()
    assert sorted(p.name for p in folder.iterdir()) == ["config.yaml", "metrics.json", "trials.npz"]
    monkeypatch.undo()
    check = cli.invoke(app, ["run", "--check", str(folder)])
    assert check.exit_code == 0, check.output  # the kept result is the run's


def test_a_metrics_failure_after_the_run_keeps_the_trials(tmp_path, monkeypatch):
    import ilctrack.results.run_folder as run_folder

    real = run_folder.metrics
    monkeypatch.setattr(
        run_folder, "write_json", lambda path, data: (_ for _ in ()).throw(ValueError("bad float"))
    )
    config = write_config(tmp_path, small())
    done = cli.invoke(app, ["run", str(config), "-q", "--results-dir", str(tmp_path / "r")])
    assert done.exit_code == 1, done.output
    line = one_line(done.output)
    assert "ValueError: bad float" in line and "were saved to " in line, line
    kept = Path(line.rsplit("were saved to ", 1)[1])
    (run,) = kept.iterdir()
    assert {"config.yaml", "trials.npz"} <= {p.name for p in run.iterdir()}
    assert not (tmp_path / "r").exists() or not list((tmp_path / "r").iterdir())
    assert real is run_folder.metrics


# --- 13. misleading text -------------------------------------------------------------------


@pytest.mark.parametrize(
    "name",
    [
        "a,b",
        "a\nb",
        'a"b',
        "a'b",
        "a`b",
        "a\tb",
        "a\x1b[2Jb",
        "a\u202eb",
        "a\x00b",
        "a\u2028b",
        " a",
        "a ",
    ],
)
@pytest.mark.parametrize("field", ["name", "unit"])
def test_a_signal_name_is_plain_text(tmp_path, name, field):
    signal = {"name": "x", field: name}
    data = small(signals={"inputs": [signal, {"name": "u2"}]})
    config = write_config(tmp_path, data)
    done = cli.invoke(app, ["validate", str(config)])
    assert done.exit_code == 2, done.output
    line = one_line(done.output)
    assert line.startswith(f"error: {config}: signals.inputs.0.{field}: may not "), line
    assert "\x1b" not in line and "\u202e" not in line


@pytest.mark.parametrize("name", ["a_x", "x [m]", "θ", "a-b.c", "$v$", "m/s^2"])
def test_plain_names_are_kept(name):
    cfg = ilctrack.load_config(small(signals={"inputs": [{"name": name}, {"name": "u2"}]}))
    assert cfg.signals.inputs[0].name == name


@pytest.mark.parametrize(
    "overrides, what",
    [
        ("controller.tolerance=1e-4", "got a string 'controller.tolerance=1e-4': put it in a list"),
        (b"controller.tolerance=1e-4", "got bytes"),
        ({"controller.tolerance": 1e-4}, "got a mapping"),
        (None, "got NoneType"),
    ],
)
def test_overrides_must_be_a_list_of_strings(tmp_path, overrides, what):
    config = write_config(tmp_path, small())
    for source in (config, small()):
        with pytest.raises(TypeError, match=r"^overrides: must be a list of 'KEY=VALUE' strings"):
            ilctrack.load_config(source, overrides=overrides)
    with pytest.raises(TypeError) as info:
        load_config(config, overrides)
    assert what in str(info.value)
    with pytest.raises(TypeError, match=r"^overrides\[1\]: must be a 'KEY=VALUE' string"):
        ilctrack.load_config(config, overrides=["seed=1", 5])


def test_a_list_of_overrides_still_works(tmp_path):
    config = write_config(tmp_path, small())
    cfg = ilctrack.load_config(config, overrides=("controller.tolerance=1e-4",))
    assert cfg.controller.tolerance == 1e-4


def test_run_check_prints_no_escape_sequences(folder, tmp_path):
    import json
    import shutil

    hostile = tmp_path / "run\x1b[2J\x1b]0;owned\x07\u202e"
    shutil.copytree(folder, hostile)
    metrics = json.loads((hostile / "metrics.json").read_text())
    metrics["\x1b[31mred\u202e"] = "\x1b[2J"
    metrics["status"] = "\x1b[1mconverged\u202e"
    (hostile / "metrics.json").write_text(json.dumps(metrics))
    done = cli.invoke(app, ["run", "--check", str(hostile)])
    assert done.exit_code == 1, done.output
    for bad in ("\x1b", "\x07", "\u202e"):
        assert bad not in done.output
    assert "\\x1b[2J" in done.output  # shown, as an escape


# --- 14. every discriminated union, with unknown and misspelt kinds ------------------------


def _kind_unions(model: type[BaseModel], prefix: tuple = ()) -> dict[tuple, list[type[BaseModel]]]:
    """Every field of the schema whose value is one of several models chosen by `kind`:
    {path of (field, member kind needed to get there) steps: the members}."""
    from ilctrack.config.load import _models_in

    found: dict[tuple, list[type[BaseModel]]] = {}
    for name, info in model.model_fields.items():
        members = _models_in(info.annotation)
        kinds = [m for m in members if kind_tag(m) is not None]
        if len(kinds) > 1 and typing.get_origin(info.annotation) is not list:
            found[(*prefix, name)] = kinds
        for member in members:
            if prefix.count(name) > 1:  # no loops
                continue
            step = (name, kind_tag(member)) if len(kinds) > 1 else (name, None)
            found.update(_kind_unions(member, (*prefix, step)))
    return found


def _union_paths() -> dict[str, tuple]:
    out = {}
    for path in _kind_unions(ExperimentConfig):
        *steps, last = path
        out[".".join([s[0] if isinstance(s, tuple) else s for s in steps] + [last])] = path
    return out


UNIONS = _union_paths()


def test_the_unions_found_include_those_issue_22_names():
    names = set(UNIONS)
    assert {
        "plant",
        "nominal",
        "reference",
        "controller",
        "controller.mpc",
        "controller.learning",
    } <= names, names


def _base_for(path: tuple) -> dict:
    """A valid config (data) in which the union at ``path`` is reached."""
    data = copy.deepcopy(small())
    node = data
    for step in path[:-1]:
        name, kind = step if isinstance(step, tuple) else (step, None)
        if kind is not None and name == "controller":
            node[name] = (
                copy.deepcopy(small(kind)["controller"])
                if (ROOT / f"configs/{kind}.yaml").exists()
                else {"kind": kind}
            )
        elif kind is not None:
            node[name] = {
                "kind": kind,
                **{k: v for k, v in (node.get(name) or {}).items() if k != "kind"},
            }
        else:
            node.setdefault(name, {})
        node = node[name]
    return data, node


def _misspelt(kinds: list[str]) -> list[str]:
    out = ["odee", "", "KIND"]
    for kind in kinds:
        out += [kind + "x", kind[:-1] if len(kind) > 1 else kind + kind, kind.upper()]
    return [k for k in out if k not in kinds]


@pytest.mark.parametrize("where", list(UNIONS))
def test_an_unknown_kind_in_every_union_lists_the_known_ones(tmp_path, where):
    path = UNIONS[where]
    kinds = [kind_tag(m) for m in _kind_unions(ExperimentConfig)[path]]
    data, parent = _base_for(path)
    for bad in _misspelt(kinds):
        parent[path[-1]] = {"kind": bad}
        config = write_config(tmp_path, data)
        done = cli.invoke(app, ["validate", str(config)])
        assert done.exit_code == 2, (where, bad, done.output)
        line = one_line(done.output)
        assert f": {where}.kind: " in line, (where, bad, line)
        assert all(repr(k) in line for k in kinds), (where, bad, line)
        guess = [k for k in kinds if bad in (k + "x", k[:-1], k.upper())]
        if guess and len(bad) > 2:
            assert "did you mean" in line, line
    for bad in ([1], {"a": 1}, 3, None, True):  # not a name at all
        parent[path[-1]] = {"kind": bad}
        config = write_config(tmp_path, data)
        done = cli.invoke(app, ["validate", str(config)])
        assert done.exit_code == 2, (where, bad, done.output)
        one_line(done.output)


def _literal_fields(model: type[BaseModel], data: dict, prefix: str = ""):
    """(dotted path, parent mapping, field, choices) of every Literal field of ``model``
    with two or more choices, at ``data`` (a config's mapping for ``model``) and inside the
    sections ``data`` holds; a union's member is the one ``data``'s kind names."""
    from ilctrack.config.load import _models_in

    for name, info in model.model_fields.items():
        annotation = info.annotation
        literal = typing.get_origin(annotation) is typing.Literal
        choices = typing.get_args(annotation) if literal else ()
        if len(choices) > 1:
            yield f"{prefix}{name}", data, name, [str(c) for c in choices]
        value = data.get(name)
        if isinstance(value, dict):
            members = _models_in(annotation)
            if len(members) > 1:
                members = [m for m in members if kind_tag(m) == value.get("kind", "ss")]
            for member in members[:1]:
                yield from _literal_fields(member, value, f"{prefix}{name}.")


SHIPPED = sorted(p for p in (ROOT / "configs").glob("*.yaml") if not p.name.startswith("sweep_"))


def test_every_misspelt_choice_of_every_shipped_config_is_one_line_naming_it():
    seen = set()
    for config in SHIPPED:
        data = yaml.safe_load(config.read_text())
        base = ExperimentConfig  # the schema of the whole file
        for where, parent, field, choices in list(_literal_fields(base, data)):
            original = parent.get(field, None)
            had = field in parent
            for bad in {choices[0] + "x", choices[-1].upper(), "zz"} - set(choices):
                parent[field] = bad
                with pytest.raises(ConfigError) as info:
                    ilctrack.load_config(copy.deepcopy(data))
                message = str(info.value)
                assert message.startswith(f"config: {where}: ") or message.startswith(
                    f"config: {where.rsplit('.', 1)[0]}.kind: "
                ), (config.name, where, bad, message)
                if bad != "zz":
                    assert "did you mean" in message, message
                seen.add(where)
            if had:
                parent[field] = original
            else:
                del parent[field]
    # the sections issue 22 names are among them (the unions' kinds: the test above)
    assert {
        "disturbance.repeating.kind",
        "controller.q_filter.padding",
        "controller.norm",
        "controller.mpc.backend",
        "controller.learning.init",
    } <= seen, sorted(seen)


def _numeric_fields(model: type[BaseModel], data: dict, prefix: str = ""):
    """(dotted path, parent mapping, field) of every number or integer field of ``model``
    at ``data`` and inside the sections ``data`` holds (a union's member by its kind)."""
    from ilctrack.config.load import _models_in

    for name, info in model.model_fields.items():
        annotation = info.annotation
        if annotation in (float, int) or {float, int} & set(typing.get_args(annotation)):
            yield f"{prefix}{name}", data, name
        value = data.get(name)
        if isinstance(value, dict):
            members = _models_in(annotation)
            if len(members) > 1:
                members = [m for m in members if kind_tag(m) == value.get("kind", "ss")]
            for member in members[:1]:
                yield from _numeric_fields(member, value, f"{prefix}{name}.")


EXTREMES = [0, -1, 1e-300, 1e300, 2**63]


@pytest.mark.parametrize("kind", ["ilc_qp", "mpc", "ilc_mf", "mpc_ilc", "servo_noisy_filtered"])
def test_every_number_validate_accepts_runs(kind):
    # issue 22.12: a valid config runs. Every numeric field of the law's config, set to
    # each extreme: refused in one line by validation, or the run ends with a status.
    from ilctrack.experiment.runner import run_experiment

    data = small(kind)
    ilctrack.load_config(copy.deepcopy(data))  # valid as it is
    fields = [f for f in _numeric_fields(ExperimentConfig, data) if f[0] not in ("dt", "duration")]
    assert len(fields) >= 5
    ran = 0
    for where, parent, field in fields:
        had, original = field in parent, parent.get(field)
        for value in EXTREMES:
            parent[field] = value
            try:
                cfg = ilctrack.load_config(copy.deepcopy(data))
            except ConfigError as exc:
                assert "\n" not in str(exc)
                continue
            result = run_experiment(cfg)
            assert result.status in (
                "converged",
                "max_iterations",
                "diverged",
                "completed",
                "solver_failed",
            ), (where, value, result.status)
            ran += 1
        if had:
            parent[field] = original
        else:
            del parent[field]
    assert ran > 0


@pytest.mark.parametrize(
    "field, kind",
    [
        ("controller.max_iterations", "ilc_qp"),
        ("controller.max_iterations", "ilc_mf"),
        ("controller.iterations", "mpc"),
        ("controller.iterations", "mpc_offset_free"),
    ],
)
def test_a_trial_count_without_end_is_refused(tmp_path, field, kind):
    # 2**63 updates passed validation (only two trials are kept) and ran without end
    config = write_config(tmp_path, small(kind))
    done = cli.invoke(app, ["validate", str(config), "--set", f"{field}={2**63}"])
    assert done.exit_code == 2, done.output
    assert f"{field}: input should be less than or equal to 10000" in one_line(done.output)
    done = cli.invoke(app, ["validate", str(config), "-q", "--set", f"{field}=10000"])
    assert done.exit_code == 0, done.output


def test_a_compare_whose_figure_fails_keeps_its_runs(tmp_path, monkeypatch):
    from ilctrack.results.comparison import Comparison

    def broken(self, *args, **kwargs):
        raise ValueError("mathtext: unknown symbol")

    monkeypatch.setattr(Comparison, "plot", broken)
    configs = [write_config(tmp_path, small(kind), f"{kind}.yaml") for kind in ("ilc_qp", "mpc")]
    done = cli.invoke(
        app, ["compare", *map(str, configs), "-q", "--results-dir", str(tmp_path / "r")]
    )
    assert done.exit_code == 1, done.output
    line = one_line(done.output)
    assert "ValueError: mathtext: unknown symbol" in line and "were saved to " in line, line
    kept = Path(line.rsplit("were saved to ", 1)[1])
    runs = sorted(kept.iterdir())
    assert len(runs) == 2
    for run in runs:
        assert {"config.yaml", "metrics.json", "trials.npz"} == {p.name for p in run.iterdir()}
    # nothing that looks like a finished compare folder
    assert not [p for p in (tmp_path / "r").iterdir() if not p.name.startswith(".")]


@pytest.mark.parametrize("side", list(CONFIG_FILES))
def test_a_csv_of_line_breaks_is_counted_before_it_is_split(tmp_path, monkeypatch, side):
    # 256 MB of line breaks would be a list of 2 GB: the lines are counted first (the
    # bound is lowered here so that a small file shows it)
    import ilctrack.core.csvio as csvio

    monkeypatch.setattr(csvio, "MAX_CSV_LINES", 1000)
    path = tmp_path / "breaks.csv"
    path.write_text("\n" * 10_000)
    section, field = CONFIG_FILES[side]
    config = write_config(tmp_path, small(**section(path)))
    done = cli.invoke(app, ["validate", str(config)])
    assert done.exit_code == 2, done.output
    line = one_line(done.output)
    assert line.startswith(f"error: {config}: {field}: {path}: ") and "10001 lines" in line, line
