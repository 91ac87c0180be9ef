"""Every way a config can be wrong gets one line naming the file, the dotted field and the
problem, and exit code 2, from every command that reads a config; none gives a traceback.

The battery drives the real CLI (typer's CliRunner) on files written into tmp_path; the
property-based test mutates the paper's configs at random and checks that ``validate``
and ``check-contraction`` always end in 0 to 4, with one ``error:`` line for a 2.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.config.load import load_config, parse_yaml, validate
from ilctrack.criterion.contraction import require_invertible_nominal
from ilctrack.paper.configs import CONTROLLERS, paper_config

runner = CliRunner()
COMMANDS = ("validate", "check-contraction", "run")
DROP = object()  # a key to delete


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def paper(kind: str = "ilc_qp", **changes) -> dict:
    """The paper's config for ``kind`` with ``a__b__0=value`` changes (DROP deletes)."""
    data = paper_config(kind)
    if {"plant", "nominal"} & set(changes):
        del data["signals"]  # the paper's names and units fit 2 inputs and 2 outputs
    for key, value in changes.items():
        node = data
        *path, last = key.split("__")
        for part in path:
            node = node[int(part)] if isinstance(node, list) else node[part]
        if value is DROP:
            del node[last]
        else:
            node[int(last) if isinstance(node, list) else last] = value
    return data


def text(data: dict) -> str:
    return yaml.safe_dump(data, sort_keys=False)


def siso(a: float, b: float = 1.0, c: float = 1.0, kind: str = "ilc_qp", **top) -> dict:
    """dx/dt = a x + b u, y = c x as plant and nominal, 30 samples of a zero reference."""
    model = {"A": [[a]], "B": [[b]], "C": [[c]]}
    data = paper(kind, plant=model, nominal=model, x0=None, duration=3.0)
    data["reference"] = {"kind": "samples", "values": [[0.0]] * 30}
    data["controller"]["init"] = "zeros"
    data.update(top)
    return data


PAPER_TEXT = text(paper_config("ilc_qp"))
KIND_LINE = PAPER_TEXT.splitlines().index("  kind: ilc_qp") + 1
# Outputs x and y of the paper's plant, but no input reaches x: C B_d has a zero row.
UNREACHED = {
    "A": [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 0]],
    "B": [[0, 0], [1, 0], [0, 0], [0, 1]],
    "C": [[1, 0, 0, 0], [0, 0, 1, 0]],
}
# Both inputs push both velocities alike: C B_d has rank 1.
ALIKE = {**UNREACHED, "A": paper_config("ilc_qp")["nominal"]["A"], "B": [[0, 0], [1, 1]] * 2}
ONE_INPUT = {**ALIKE, "B": [[0], [1], [0], [1]]}
THREE_INPUTS = {**ALIKE, "B": [[0, 0, 0], [1, 0, 1], [0, 0, 0], [0, 1, 1]]}

# id: (config as text or mapping, what the one line must contain after "FILE: ")
CASES: dict[str, tuple[str | bytes | dict, str]] = {
    # the file and its YAML
    "empty file": ("", "is empty; a config is a mapping of keys"),
    "only a comment": ("# nothing here\n", "is empty"),
    "a list at top level": ("- 1\n- 2\n", "must be a mapping of keys (name, dt, plant, ...)"),
    "a scalar at top level": ("42\n", "must be a mapping of keys (name, dt, plant, ...), got 42"),
    "YAML syntax": (
        "name: x\ndt: [0.1\nplant: {}\n",
        "invalid YAML: line 3, column 6: expected ',' or ']'",
    ),
    "unclosed quote": ("name: 'x\n", "invalid YAML: line 2, column 1: found unexpected end"),
    "tab indentation": (
        PAPER_TEXT.replace("  kind: ilc_qp", "\tkind: ilc_qp"),
        f"invalid YAML: line {KIND_LINE}, column 1: found character '\\t' that cannot start "
        "any token (YAML indents with spaces, never tabs)",
    ),
    "duplicate key": (PAPER_TEXT + "dt: 0.2\n", "duplicate key 'dt' (first given on line 2)"),
    "duplicate nested key": (
        "name: x\ncontroller:\n  kind: ilc_qp\n  kind: mpc\n",
        "invalid YAML: line 4, column 3: duplicate key 'kind' (first given on line 3)",
    ),
    "two documents": (PAPER_TEXT + "---\nname: y\n", "but found another document"),
    "undefined alias": ("name: *base\n", "invalid YAML: line 1, column 7: found undefined alias"),
    "python tag": ("name: !!python/object:os.system x\n", "could not determine a constructor"),
    "bad explicit int": ("name: x\ndt: !!int fast\n", "invalid YAML: line 2, column 5: invalid"),
    "integer of 5000 digits": ("dt: " + "9" * 5000 + "\n", "an integer of more than 4300 digits"),
    "NUL byte": ("name: x\x00\n", "invalid YAML: line 1, column 8: character"),
    "not UTF-8": (b"name: \xff\xfe\n", "not UTF-8 text: line 1, column 7: byte 0xff"),
    "UTF-16": (PAPER_TEXT.encode("utf-16"), "not UTF-8 text: line 1, column 1"),
    "nested too deeply": ("x0: " + "[" * 5000 + "]" * 5000 + "\n", "nested too deeply"),
    # unknown keys, with a did-you-mean
    "misspelt top-level key": (
        {**paper(controller=DROP), "contoller": paper()["controller"]},
        "contoller: unknown key; did you mean 'controller'?",
    ),
    "unknown top-level key": ({**paper(), "zzz": 1}, "zzz: unknown key; known keys: name, dt,"),
    "unknown plant key": (
        paper(plant__Q=[[0]]),
        "plant.Q: unknown key; known keys: kind, A, B, C, D, dt",
    ),
    "plant with feedthrough": (
        paper(plant__D=[[0, 0], [0, 1.5]]),
        "plant.D: direct feedthrough (D != 0) is not supported",
    ),
    "misspelt controller key": (
        paper(controller__tolerence=0.1),
        "controller.tolerence: unknown key; did you mean 'tolerance'?",
    ),
    "misspelt reference key": (
        paper(reference={"kind": "paper_circle", "radiuss": 2}),
        "reference.radiuss: unknown key; did you mean 'radius'?",
    ),
    "misspelt waypoint key": (
        paper(collocation={"waypoints": [{"fraction": 0.5, "positon": [0, 0]}]}),
        "collocation.waypoints.0.positon: unknown key; did you mean 'position'?",
    ),
    "a key that is a number": ({**paper(), 5: 1}, "5: keys must be names"),
    # missing or null sections
    "no name": (paper(name=DROP), "name: required, but missing"),
    "plant a list": (paper(plant=[1, 2]), "plant: must be a mapping of keys kind, A, B, C"),
    "controller null": (
        paper(controller=None),
        "controller: must be a mapping with a 'kind', one of 'mpc', 'dc', 'ilc_qp'",
    ),
    "controller a string": (paper(controller="ilc_qp"), "controller: must be a mapping"),
    "controller without kind": ({**paper(), "controller": {}}, "controller: needs a 'kind', one"),
    "controller kind pid": (paper(controller__kind="pid"), "controller.kind: 'pid' is not one of"),
    "controller kind typo": (paper(controller__kind="ilc-qp"), "did you mean 'ilc_qp'?"),
    "reference kind square": (
        paper(reference={"kind": "square"}),
        "reference.kind: 'square' is not one of 'paper_circle', 'samples'",
    ),
    "collocation null": (
        paper(collocation=None),
        "collocation: ilc_qp with init: dc needs a `collocation:` section",
    ),
    "collocation missing, dc": (
        paper("dc", collocation=DROP),
        "collocation: the dc controller needs a `collocation:` section",
    ),
    # matrices
    "A a string": (paper(plant__A="abc"), "plant.A: input should be a valid list, got 'abc'"),
    "A a flat list": (
        paper(plant__A=[1, 2]),
        "plant.A: must be a matrix, a list of rows such as [[1, 0], [0, 1]]; row 0 is 1",
    ),
    "A empty": (paper(plant__A=[]), "plant.A: must be a non-empty matrix (a list of rows)"),
    "A one empty row": (paper(plant__A=[[]]), "plant.A: must be a non-empty matrix"),
    "A not square": (
        paper(plant__A=[[0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1]]),
        "plant.A: must be square (nstates x nstates), got 3x4",
    ),
    "B ragged": (
        paper(plant__B=[[0, 0], [1], [0, 0], [0, 1]]),
        "plant.B: rows have different lengths [1, 2]",
    ),
    "B does not fit A": (
        paper(plant__B=[[0, 0], [1, 0], [0, 0]]),
        "plant.B: must have nstates = 4 rows to fit A (4x4), got 3x2",
    ),
    "C does not fit A": (
        paper(plant__C=[[1, 0, 0], [0, 0, 1]]),
        "plant.C: must have nstates = 4 columns to fit A (4x4), got 2x3",
    ),
    "nominal of other size": (
        paper(nominal__B=[[0], [1], [0], [0]]),
        "nominal: must have the plant's dimensions (nstates, ninputs, noutputs) = (4, 2, 2), "
        "got (4, 1, 2): nominal.B is 4x1, plant.B is 4x2",
    ),
    "boolean in a matrix": (
        paper(plant__A__0__1=True),
        "plant.A.0.1: input should be a valid number, got True",
    ),
    "nan in a matrix": (
        PAPER_TEXT.replace("- 0.8", "- .nan", 1),
        "plant.A.0.1: input should be a finite number, got nan",
    ),
    # numbers
    "dt a boolean": (paper(dt=True), "dt: input should be a valid number, got True"),
    "dt a word": (paper(dt="fast"), "dt: input should be a valid number, got 'fast'"),
    "dt infinite": (
        PAPER_TEXT.replace("dt: 0.1", "dt: .inf"),
        "dt: input should be a finite number, got inf",
    ),
    "dt zero": (paper(dt=0), "dt: input should be greater than 0, got 0"),
    "dt negative": (paper(dt=-0.1), "dt: input should be greater than 0, got -0.1"),
    "dt a huge integer": (
        paper(dt=10**400),
        "dt: input should be a finite number, got an integer of 400 digits",
    ),
    "duration not a multiple of dt": (
        paper(duration=10.05),
        "duration: must be a whole multiple of dt = 0.1, got 10.05 (100.5 steps)",
    ),
    "duration shorter than dt": (paper(duration=0.05), "duration: must be a whole multiple"),
    "too many steps": (
        paper(duration=1e12),
        "duration: duration / dt = 1e+13 steps; ilctrack runs at most 1000000 per trial",
    ),
    "dt subnormal": (paper(dt=5e-324), "duration: duration / dt = inf steps"),
    "name a number": (paper(name=5), "name: input should be a valid string, got 5"),
    "name with a slash": (paper(name="a b/c"), "name: may hold only letters, digits"),
    "tolerance nan": (
        paper(controller__tolerance=math.nan),
        "controller.tolerance: input should be a finite number, got nan",
    ),
    "tolerance a word": (
        paper("ilc_lqr", controller__tolerance="small"),
        "controller.tolerance: input should be a valid number, got 'small'",
    ),
    "norm 3": (
        paper(controller__norm=3),
        "controller.norm: input should be 'inf', '2' or 'rms', got '3'",
    ),
    "solver typo": (paper(controller__solver="clarabl"), "did you mean 'clarabel'?"),
    "max_iterations negative": (
        paper(controller__max_iterations=-1),
        "controller.max_iterations: input should be greater than or equal to 0, got -1",
    ),
    "max_iterations fractional": (
        paper(controller__max_iterations=2.5),
        "controller.max_iterations: input should be a valid integer, got 2.5",
    ),
    "max_iterations a boolean": (
        paper(controller__max_iterations=True),
        "controller.max_iterations: input should be a valid integer, got True",
    ),
    "max_iterations a string": (
        paper(controller__max_iterations="10"),
        "controller.max_iterations: input should be a valid integer, got '10'",
    ),
    "seed fractional": (paper(seed=1.5), "seed: input should be a valid integer, got 1.5"),
    "horizon 0": (
        paper("mpc", controller__horizon=0),
        "controller.horizon: input should be greater than or equal to 1, got 0",
    ),
    "horizon longer than the trial": (
        paper("mpc", controller__horizon=500),
        "controller.horizon: 500 steps exceeds the trial, N = 100",
    ),
    "divergence_factor 1": (
        paper(controller__divergence_factor=1),
        "controller.divergence_factor: input should be greater than 1",
    ),
    # weights
    "Q of the wrong size": (
        paper("mpc", controller__Q=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
        "controller.Q: must be a scalar or 2x2, got 3x3",
    ),
    "Q a word": (
        paper("mpc", controller__Q="abc"),
        "controller.Q: must be a number (s, meaning s I) or a matrix (a list of rows), got 'abc'",
    ),
    "Q a flat list": (paper("mpc", controller__Q=[1, 2]), "controller.Q: must be a matrix"),
    "Q empty": (paper("mpc", controller__Q=[]), "controller.Q: must be a non-empty matrix"),
    "Q negative": (paper("mpc", controller__Q=-1), "controller.Q: must be >= 0, got -1.0"),
    "R not symmetric": (
        paper("mpc", controller__R=[[1, 2], [0, 1]]),
        "controller.R: must be symmetric",
    ),
    "R indefinite": (
        paper("mpc", controller__R=[[1, 0], [0, -1]]),
        "controller.R: must be positive semidefinite",
    ),
    "ILC-LQR Q singular": (
        paper("ilc_lqr", controller__Q=[[1, 0], [0, 0]]),
        "controller.Q: ILC-LQR needs Q positive definite",
    ),
    "ILC-LQR Q zero": (paper("ilc_lqr", controller__Q=0), "ILC-LQR needs Q positive definite"),
    "ILC-LQR Q neither block nor lifted": (
        paper("ilc_lqr", controller__Q=[[1.0] * 3] * 3),
        "controller.Q: must be a scalar or 2x2 or 200x200, got 3x3",
    ),
    # vectors and limits
    "input_limits one number": (paper(input_limits=[1]), "input_limits: must have 2 entries"),
    "input_limits three numbers": (
        paper(input_limits=[1, 2, 3]),
        "input_limits: must have 2 entries, got 3",
    ),
    "input_limits min > max": (
        paper(input_limits=[5, -5]),
        "input_limits: min must not exceed max, got [5.0, -5.0]",
    ),
    "input_limits a word": (paper(input_limits="big"), "input_limits: input should be a valid"),
    "x0 too short": (paper(x0=[0, 0]), "x0: must have nstates = 4 entries, got 2"),
    "center one number": (
        paper(reference={"kind": "paper_circle", "center": [0]}),
        "reference.center: must have 2 entries, got [0]",
    ),
    "reference samples of the wrong shape": (
        paper(reference={"kind": "samples", "values": [[0, 0]]}),
        "reference.values: must be N x noutputs = 100x2, got 1x2",
    ),
    "circle for one output": (
        paper("dc", plant__C=[[1, 0, 0, 0]], nominal__C=[[1, 0, 0, 0]]),
        "reference: paper_circle needs noutputs = 2, the plant has 1",
    ),
    "waypoint of the wrong length": (
        paper(collocation={"waypoints": [{"fraction": 0.5, "position": [0, 0, 0]}]}),
        "collocation.waypoints.0.position: must have noutputs = 2 entries, got 3",
    ),
    "waypoint fraction 1.5": (
        paper(collocation={"waypoints": [{"fraction": 1.5, "position": [0, 0]}]}),
        "collocation.waypoints.0.fraction: input should be less than 1, got 1.5",
    ),
    "waypoint at x0": (
        paper(collocation={"waypoints": [{"fraction": 0.001, "position": [0, 0]}]}),
        "collocation.waypoints.0.fraction: 0.001 of N = 100 rounds to step 0, x0",
    ),
    "two waypoints at one step": (
        paper(
            "dc",
            collocation={
                "waypoints": [
                    {"fraction": 0.5, "position": [0, 0]},
                    {"fraction": 0.501, "position": [1, 0]},
                ]
            },
        ),
        "collocation.waypoints.1.fraction: 0.501 of N = 100 rounds to step 50, as waypoint 0",
    ),
    "terminal_state too short": (
        paper(collocation__terminal_state=[0]),
        "collocation.terminal_state: must have nstates = 4 entries, got 1",
    ),
    # models a law cannot use
    "discretisation overflows": (
        paper(nominal__A__0__0=1e5),
        "nominal.A: the zero-order-hold discretisation at dt = 0.1 overflows",
    ),
    "huge B": (
        paper("mpc", plant__B__1__0=1e308),
        "plant.B: the zero-order-hold discretisation at dt = 0.1 overflows",
    ),
    "lifted G overflows": (
        siso(7000.0),
        "nominal.A: the lifted model G overflows: C A^k B is not a finite number from k = 1",
    ),
    # (solver direct runs at any N on the simulated G; cvxpy needs the dense matrix)
    "lifted G too large": (
        paper(duration=300.0, controller__solver="clarabel"),
        "duration: ilc_qp with solver clarabel builds the lifted G_nominal, (N noutputs) x "
        "(N ninputs) = 6000x6000",
    ),
    "dense representation too large": (
        paper(duration=300.0, nominal__representation="lifted"),
        "nominal.representation: a dense lifted G is (N noutputs) x (N ninputs) = 6000x6000",
    ),
    "ILC-QP with fewer inputs than outputs": (
        paper(plant=ONE_INPUT, nominal=ONE_INPUT),
        "controller.kind: ilc_qp solves G_nominal du = e, which needs ninputs >= noutputs, "
        "got 1 inputs and 2 outputs",
    ),
    "ILC-LQR not square": (
        paper("ilc_lqr", plant=THREE_INPUTS, nominal=THREE_INPUTS),
        "controller.kind: ilc_lqr needs G_nominal square, ninputs = noutputs, got 3 inputs",
    ),
    "ILC-MF not square": (
        paper("ilc_mf", plant=ONE_INPUT, nominal=ONE_INPUT),
        "controller.kind: ilc_mf runs the plant on its own error, so it needs ninputs = noutputs",
    ),
    "ILC-QP, an output no input reaches": (
        paper(plant=UNREACHED, nominal=UNREACHED),
        "nominal.C: C B_d, the nominal model's first Markov parameter at dt = 0.1, is singular "
        "(2x2, condition number inf): output 0 (row 0 of C) responds to the inputs",
    ),
    "ILC-LQR, inputs that act alike": (
        paper("ilc_lqr", nominal=ALIKE),
        "nominal.B: C B_d, the nominal model's first Markov parameter at dt = 0.1, is singular",
    ),
    "ILC-QP, zero input matrix": (
        paper(nominal__B=[[0, 0]] * 4),
        "nominal.B: C B_d, the nominal model's first Markov parameter at dt = 0.1, is singular "
        "(2x2, condition number inf): no output responds to any input within one step",
    ),
    "ILC-QP, relative degree too high for dt": (
        # y_1 is a position (C B_d ~ dt^2 / 2), y_2 a velocity (C B_d ~ dt)
        paper(
            dt=1e-13,
            duration=1e-11,
            plant__C=[[1, 0, 0, 0], [0, 0, 0, 1]],
            nominal__C=[[1, 0, 0, 0], [0, 0, 0, 1]],
        ),
        "nominal.C: C B_d, the nominal model's first Markov parameter at dt = 1e-13, is singular "
        "(2x2, condition number 2e+13): output 0 (row 0 of C) responds to the inputs within one "
        "step not at all or 1e+12 times less than the others",
    ),
}


def write(tmp_path: Path, config: str | bytes | dict, name: str = "config.yaml") -> Path:
    path = tmp_path / name
    if isinstance(config, bytes):
        path.write_bytes(config)
    else:
        path.write_text(config if isinstance(config, str) else text(config))
    return path


def invoke_each(path: Path, *args, results: Path):
    """``validate``, ``check-contraction`` and ``run`` on one config file."""
    for command in COMMANDS:
        extra = ("--results-dir", results) if command == "run" else ()
        yield command, invoke(command, path, *args, *extra)


def assert_one_error_line(result, start: str, expected: str) -> str:
    """Exit 2, no exception escaped, and one line: ``start``..., containing ``expected``."""
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit), repr(result.exception)
    assert "Traceback" not in result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1, result.output
    assert lines[0].startswith(start), lines[0]
    assert expected in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize("case", list(CASES))
def test_bad_config_is_one_line_naming_file_and_field(tmp_path, case):
    config, expected = CASES[case]
    path = write(tmp_path, config)
    for _, result in invoke_each(path, results=tmp_path / "results"):
        assert_one_error_line(result, f"error: {path}: ", expected)
    assert not (tmp_path / "results").exists()


@pytest.mark.parametrize("plant", [DROP, None], ids=["no plant", "plant null"])
def test_a_config_without_plant_validates_but_cannot_be_simulated(tmp_path, plant):
    # a learning-only config (ilctrack learn on a real machine) has no plant
    path = write(tmp_path, paper(plant=plant))
    assert invoke("validate", path).exit_code == 0
    for command in ("run", "check-contraction"):
        result = invoke(
            command, path, *(("--results-dir", tmp_path / "r") if command == "run" else ())
        )
        assert_one_error_line(
            result, f"error: {path}: ", f"plant: {command} simulates the actual plant"
        )


def test_the_battery_starts_from_configs_that_are_valid(tmp_path):
    for kind in CONTROLLERS:
        assert invoke("validate", write(tmp_path, paper_config(kind))).exit_code == 0
    assert invoke("validate", write(tmp_path, siso(-1.0))).exit_code == 0


@pytest.mark.parametrize(
    "path_of,expected",
    [
        (lambda tmp: tmp / "missing.yaml", "no such file"),
        (lambda tmp: tmp, "is a directory, not a config file"),
        (lambda tmp: write(tmp, PAPER_TEXT) / "inside", "cannot read: Not a directory"),
    ],
    ids=["missing", "a directory", "below a file"],
)
def test_a_file_that_cannot_be_read(tmp_path, path_of, expected):
    path = path_of(tmp_path)
    for _, result in invoke_each(path, results=tmp_path / "results"):
        assert_one_error_line(result, f"error: {path}: ", expected)


@pytest.mark.skipif(
    not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root reads a chmod 000 file"
)
def test_a_file_without_read_permission(tmp_path):
    path = write(tmp_path, PAPER_TEXT)
    path.chmod(0)
    try:
        for _, result in invoke_each(path, results=tmp_path / "results"):
            line = assert_one_error_line(result, f"error: {path}: ", "cannot read")
            assert "Permission denied" in line
    finally:
        path.chmod(0o600)


@pytest.mark.parametrize(
    "override,expected",
    [
        ("controller.horizon", "--set controller.horizon: expected KEY=VALUE"),
        ("=1", "--set =1: expected KEY=VALUE"),
        ("a..b=1", "--set a..b=1: 'a..b' has an empty part between dots"),
        ("x0=[1", "--set x0=[1: the value is not valid YAML: line 1, column 3"),
        ("dt.x=1", "--set dt.x=1: dt is a value (0.1), not a mapping or a list, so it has no 'x'"),
        ("plant.A.9.0=1", "--set plant.A.9.0=1: plant.A is a list of 4; '9' is not one of its"),
        ("plant.A.-1.0=1", "plant.A is a list of 4; '-1' is not one of its indices (0 to 3)"),
        ("plant.A.0=5", "plant.A: must be a matrix, a list of rows"),
        ("controller.tolerence=1", "controller.tolerence: unknown key; did you mean 'tolerance'?"),
        (
            "controller.tolerance=abc",
            "controller.tolerance: input should be a valid number, got 'abc' "
            "(set by --set controller.tolerance=abc)",
        ),
        (
            "controller.max_iterations=-1",
            "(set by --set controller.max_iterations=-1)",
        ),
    ],
)
def test_a_bad_override_names_the_file_and_the_override(tmp_path, override, expected):
    path = write(tmp_path, PAPER_TEXT)
    for _, result in invoke_each(path, "--set", override, results=tmp_path / "results"):
        assert_one_error_line(result, f"error: {path}: ", expected)


def test_a_cross_field_error_from_an_override_says_so(tmp_path):
    path = write(tmp_path, paper_config("mpc"))
    result = invoke("validate", path, "--set", "controller.horizon=500")
    assert_one_error_line(
        result,
        f"error: {path}: controller.horizon: 500 steps exceeds the trial, N = 100 ",
        "(set by --set controller.horizon=500)",
    )


def test_a_results_folder_that_cannot_be_written(tmp_path):
    path = write(tmp_path, paper_config("dc"))
    blocker = write(tmp_path, "", "a-file")
    for results_dir, why in ((blocker, "File exists"), (blocker / "sub", "Not a directory")):
        result = invoke("run", path, "--results-dir", results_dir)
        assert_one_error_line(result, f"error: --results-dir {results_dir}: ", why)


def test_duplicate_keys_are_refused_but_merge_keys_may_be_overridden():
    base = "base: &b {tolerance: 0.5, norm: inf}\nc:\n  <<: *b\n  tolerance: 0.01\n"
    assert parse_yaml(base)["c"] == {"tolerance": 0.01, "norm": "inf"}
    with pytest.raises(yaml.YAMLError, match="duplicate key 'tolerance'"):
        parse_yaml(base + "  tolerance: 0.02\n")


def test_dates_and_exponents_read_as_yaml_1_2(tmp_path):
    body = PAPER_TEXT.replace("name: ilc_qp", "name: 2024-01-01")
    body = body.replace("tolerance: 0.01", "tolerance: 1e-3")
    cfg = load_config(write(tmp_path, body))
    assert cfg.name == "2024-01-01" and cfg.controller.tolerance == 1e-3


def test_ilc_qp_with_more_inputs_than_outputs_is_valid(tmp_path):
    # du = argmin |du| s.t. G_nominal du = e has a solution when C B_d has full row rank
    path = write(tmp_path, paper(plant=THREE_INPUTS, nominal=THREE_INPUTS))
    result = invoke("validate", path)
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize(
    "data,expected",
    [
        (
            paper(plant=THREE_INPUTS, nominal=THREE_INPUTS),
            "nominal.B: check-contraction needs G_nominal square, ninputs = noutputs, "
            "got 3 inputs and 2 outputs",
        ),
        (paper("mpc", plant=UNREACHED, nominal=UNREACHED), "nominal.C: C B_d, the nominal"),
        # (a long trial is no longer refused: tests/test_contraction_operator.py)
        (siso(7000.0, kind="mpc", controller={"kind": "mpc", "horizon": 5}), "nominal.A: the"),
    ],
    ids=["not square", "singular C B_d", "overflows"],
)
def test_require_invertible_nominal_names_the_field(data, expected):
    cfg = validate(data, "test")  # valid for its own controller
    with pytest.raises(ValueError) as info:
        require_invertible_nominal(cfg)
    assert str(info.value).startswith(expected), str(info.value)
    assert "\n" not in str(info.value)


def test_require_invertible_nominal_accepts_the_paper_setup():
    for kind in CONTROLLERS:
        require_invertible_nominal(validate(paper_config(kind), "paper"))


def test_check_contraction_on_a_nominal_it_cannot_invert_states_eq47s_status(tmp_path):
    # MPC can use this model and does not learn: its verdict is not_applicable (exit 4),
    # and eq. 47 beside it says why it has no figure; no refusal, no traceback
    path = write(tmp_path, paper("mpc", plant=UNREACHED, nominal=UNREACHED))
    assert invoke("validate", path).exit_code == 0
    result = invoke("check-contraction", path, "--json")
    assert result.exit_code == 4, result.output
    report = json.loads(result.stdout)
    assert report["status"] == "not_applicable"
    assert report["norm_2"] is None and report["norm_2_status"] == "not_invertible"


# ---------------------------------------------------------------------------------------
# Property: random mutations of the paper's configs never crash validate or
# check-contraction. `make test` should pass --hypothesis-show-statistics so that the
# CI log shows the example count; test_mutation_example_count prints it as well.

EXAMPLES = {
    "run": 0,
    "validate": {0: 0, 1: 0, 2: 0},
    "check-contraction": {0: 0, 1: 0, 2: 0, 3: 0, 4: 0},
}
MAX_EXAMPLES = 300

ODD_VALUES = st.one_of(
    st.text(max_size=6),
    st.booleans(),
    st.none(),
    # new objects each time: a shared [] or {} would carry one example's changes into the
    # next (and could end up inside itself)
    st.builds(list),
    st.builds(dict),
    st.builds(lambda: [[]]),
    st.sampled_from([math.nan, math.inf, -math.inf, 0, 0.0, -1, -1e-9, 1e308, 10**400, 2**63]),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.floats(allow_nan=True, allow_infinity=True),
    st.lists(st.lists(st.floats(-1e3, 1e3), max_size=5), max_size=5),
    st.lists(st.integers(-5, 5), max_size=5),
    st.sampled_from(["inf", "2", "rms", "mpc", "ilc_qp", "dc", "zeros", "paper_circle", "1e-3"]),
)


def _paths(node, prefix=()) -> list[tuple]:
    """Every path to a value in a config tree (dict keys and list indices)."""
    out = []
    items = node.items() if isinstance(node, dict) else enumerate(node)
    for key, value in items:
        out.append((*prefix, key))
        if isinstance(value, dict | list):
            out.extend(_paths(value, (*prefix, key)))
    return out


def _parent(data, path):
    node = data
    for key in path[:-1]:
        node = node[key]
    return node


def _typo(key: str, data) -> str:
    i = data.draw(st.integers(0, max(len(key) - 1, 0)))
    how = data.draw(st.sampled_from(["drop", "double", "swap", "upper"]))
    if how == "drop":
        return key[:i] + key[i + 1 :] or "x"
    if how == "double":
        return key[:i] + key[i : i + 1] * 2 + key[i + 1 :]
    if how == "swap" and len(key) > 1:
        j = min(i + 1, len(key) - 1)
        return key[:i] + key[j] + key[i] + key[j + 1 :] if i != j else key + "_"
    return key.upper() if key.upper() != key else key + "s"


RESHAPES = ("drop row", "drop column", "add row", "add column", "transpose")


def _reshape(matrix: list, how: str) -> list:
    if how == "drop row":
        return matrix[:-1]
    if how == "drop column":
        return [row[:-1] for row in matrix]
    if how == "add row":
        return [*matrix, [0.0] * len(matrix[0])]
    if how == "add column":
        return [[*row, 1.0] for row in matrix]
    return [list(column) for column in zip(*matrix, strict=False)]


def _is_matrix(value) -> bool:
    return (
        isinstance(value, list)
        and bool(value)
        and all(isinstance(row, list) and row for row in value)
    )


def _mutate(config: dict, data) -> None:
    """One random change to ``config``, in place."""
    paths = _paths(config)
    if not paths:
        config["name"] = data.draw(ODD_VALUES)
        return
    path = data.draw(st.sampled_from(paths))
    parent, key = _parent(config, path), path[-1]
    value = parent[key]
    options = ["delete", "replace", "replace", "wrap", "both models", "unknown key"]
    if isinstance(key, str):
        options.append("typo")
    if _is_matrix(value):
        options += ["reshape", "reshape"]
    if isinstance(value, int | float) and not isinstance(value, bool):
        options += ["perturb"] * 6  # mostly still valid: a plant, model or weight of its own
    how = data.draw(st.sampled_from(options))
    if how == "perturb":
        parent[key] = data.draw(
            st.sampled_from([0, 1, -1, 0.5, 2.0, 1e-9, 1e9])
            | st.floats(-3, 3).map(lambda x: round(x, 3))
            | st.integers(-3, 3)
        )
    elif how == "delete":
        del parent[key]
    elif how == "replace":
        parent[key] = data.draw(ODD_VALUES)
    elif how == "wrap":
        parent[key] = [value]
    elif how == "typo":
        parent[_typo(key, data)] = parent.pop(key)
    elif how == "reshape":
        parent[key] = _reshape(value, data.draw(st.sampled_from(RESHAPES)))
    elif how == "unknown key":
        mappings = [config] + [_parent(config, p)[p[-1]] for p in paths]
        node = data.draw(st.sampled_from([m for m in mappings if isinstance(m, dict)]))
        node[data.draw(st.sampled_from(["contoller", "tolerence", "D", "horizont", "x"]))] = 1
    else:  # the same change to plant and nominal: a valid config of another shape
        matrix = data.draw(st.sampled_from(["A", "B", "C"]))
        reshape = data.draw(st.sampled_from(RESHAPES))
        for model in ("plant", "nominal"):
            if isinstance(config.get(model), dict) and _is_matrix(config[model].get(matrix)):
                config[model][matrix] = _reshape(config[model][matrix], reshape)


def _corrupt_text(body: str, data) -> str:
    """A character inserted, dropped or the file cut short."""
    i = data.draw(st.integers(0, len(body)))
    how = data.draw(st.sampled_from(["insert", "drop", "cut"]))
    if how == "insert":
        return body[:i] + data.draw(st.sampled_from(list(":-[]{}\t'\"&*!#|> \n,?%@`"))) + body[i:]
    if how == "drop":
        return body[:i] + body[i + 1 :]
    return body[:i]


@settings(max_examples=MAX_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(sorted(CONTROLLERS)), data=st.data())
def test_mutated_configs_never_crash_validate_or_check_contraction(kind, data):
    config = paper_config(kind)
    if data.draw(st.booleans()):
        # short trials keep check-contraction quick; the rest run at the paper's N = 100
        config["duration"] = data.draw(st.sampled_from([2.0, 2.5, 3.0, 4.0]))
    for _ in range(data.draw(st.integers(1, 4))):
        _mutate(config, data)
    body = yaml.safe_dump([config] if data.draw(st.integers(0, 19)) == 0 else config)
    if data.draw(st.integers(0, 5)) == 0:
        body = _corrupt_text(body, data)
    EXAMPLES["run"] += 1
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "config.yaml"
        path.write_text(body)
        for command in ("validate", "check-contraction"):
            result = invoke(command, path)
            assert result.exception is None or isinstance(result.exception, SystemExit), (
                command,
                body,
                repr(result.exception),
            )
            assert "Traceback" not in result.output
            # 3: check-contraction could not state the criterion to its accuracy;
            # 4: the configured law has no linear iteration operator
            assert result.exit_code in (0, 1, 2, 3, 4), (command, result.output)
            if result.exit_code == 3:
                assert command == "check-contraction" and "cannot be stated" in result.output
            EXAMPLES[command][result.exit_code] += 1
            if result.exit_code == 2:
                lines = result.output.strip().splitlines()
                assert len(lines) == 1 and lines[0].startswith(f"error: {path}: "), result.output


def test_mutation_example_count(capsys):
    if EXAMPLES["run"] == 0:
        pytest.skip("the property test did not run in this session")
    with capsys.disabled():
        print(
            f"\nmutated configs: {EXAMPLES['run']} examples; exit codes of validate "
            f"{EXAMPLES['validate']}, of check-contraction {EXAMPLES['check-contraction']}"
        )
    assert EXAMPLES["run"] >= MAX_EXAMPLES
    # the mutations reach both sides: valid configs and every kind of refusal
    assert EXAMPLES["validate"][0] > 0 and EXAMPLES["validate"][2] > 0
