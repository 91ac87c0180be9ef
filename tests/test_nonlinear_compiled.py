"""Compiled ode models (``compile: true``, ilctrack.core.nonlinear.compiled_function).

* The compiled single steps give the interpreted path's numbers: simulation, outputs and
  linearisation of a van der Pol oscillator and a Duffing oscillator that are not in the
  repository, to 1e-12; whole ILC-QP runs of the pendulum and the arm with changed
  parameters (not the repository's numbers), compiled against interpreted, the same errors
  to 1e-10 at every trial.
* The disk cache: a second build loads the library without calling gcc; a corrupt library,
  a corrupt record and a foreign library under a forged record are each rebuilt, and the
  result is still the interpreted one.
* Without gcc: ``compile`` is one line naming the field, exit code 2, from the real CLI.
"""

from __future__ import annotations

import json
import shutil
import subprocess

import casadi as ca
import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

import ilctrack
from ilctrack.cli.app import app
from ilctrack.core import nonlinear
from ilctrack.core.nonlinear import DiscreteOde, compiled_function, ode_model

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="no gcc to compile with")

runner = CliRunner()


@pytest.fixture(autouse=True)
def cache_dir(tmp_path, monkeypatch):
    """Each test its own empty cache (never the user's)."""
    folder = tmp_path / "cache"
    monkeypatch.setenv("ILCTRACK_CACHE_DIR", str(folder))
    return folder


def van_der_pol():
    return ode_model(
        lambda x, u, p: [x.v, p.mu * (1 - x.q**2) * x.v - x.q + u.force],
        lambda x, p: [x.q, np.tanh(x.v)],
        states=["q", "v"],
        inputs=["force"],
        parameters={"mu": 1.7},
    )


def duffing():
    return ode_model(
        lambda x, u, p: [x.v, -p.d * x.v - p.a * x.q - p.b * x.q**3 + u.f1 + 0.3 * u.f2],
        lambda x, p: [x.q],
        states=["q", "v"],
        inputs=["f1", "f2"],
        parameters={"a": 0.6, "b": 2.2, "d": 0.15},
    )


@pytest.mark.parametrize("make", [van_der_pol, duffing])
def test_compiled_simulation_and_linearisation_equal_interpreted(make):
    model = make()
    interpreted = model.discretize(0.03, substeps=7)
    compiled = model.discretize(0.03, substeps=7, compiled=True)
    assert compiled._numeric("_linearisation_step").is_a("External")  # a loaded library
    rng = np.random.default_rng(7)
    u = rng.normal(0.0, 1.5, (120, model.ninputs))
    x0 = np.array([0.4, -0.2])
    xa, ya = interpreted.simulate(u, x0)
    xb, yb = compiled.simulate(u, x0)
    assert np.abs(xa).max() > 0.1  # the trajectory moves (a test that can fail)
    assert np.abs(xa - xb).max() <= 1e-12 * np.abs(xa).max()
    assert np.abs(ya - yb).max() <= 1e-12 * np.abs(ya).max()
    a, b = interpreted.linearise(u, x0), compiled.linearise(u, x0)
    for name in ("A", "B", "C", "states", "outputs"):
        want, got = getattr(a, name), getattr(b, name)
        assert np.abs(want - got).max() <= 1e-12 * max(1.0, np.abs(want).max()), name
    assert np.abs(compiled.step(x0, u[0]) - interpreted.step(x0, u[0])).max() <= 1e-15
    assert np.abs(compiled.output(x0) - interpreted.output(x0)).max() <= 1e-15


def test_compiled_jacobians_match_finite_differences():
    """The compiled linearisation is the derivative of the compiled simulation (an
    independent check, not the interpreted path's numbers)."""
    model = duffing().discretize(0.05, substeps=5, compiled=True)
    x0, u = np.array([0.3, 0.1]), np.array([[0.7, -0.4]])
    lin = model.linearise(u, x0)
    step = 1e-6
    for j in range(2):
        dx = np.eye(2)[j] * step
        central = (model.step(x0 + dx, u[0]) - model.step(x0 - dx, u[0])) / (2 * step)
        assert np.abs(lin.A[0][:, j] - central).max() < 1e-8
        du = np.eye(2)[j] * step
        central = (model.step(x0, u[0] + du) - model.step(x0, u[0] - du)) / (2 * step)
        assert np.abs(lin.B[0][:, j] - central).max() < 1e-8


def run_both(path: str, overrides: list[str]):
    plain = ilctrack.run(ilctrack.load_config(path, overrides=overrides))
    compiled_overrides = [*overrides, "plant.compile=true", "nominal.compile=true"]
    compiled_cfg = ilctrack.load_config(path, overrides=compiled_overrides)
    assert compiled_cfg.plant.compile and compiled_cfg.nominal.compile
    return plain, ilctrack.run(compiled_cfg)


def test_pendulum_ilc_qp_run_compiled_equals_interpreted():
    overrides = ["plant.parameters.m=1.35", "plant.parameters.b=0.2", "controller.max_iterations=5"]
    plain, compiled = run_both("configs/pendulum_ilc_qp.yaml", overrides)
    assert len(plain.error_history) == len(compiled.error_history) >= 4
    assert plain.error_history[-1] < 0.1 * plain.error_history[0]  # it learns
    assert np.abs(np.subtract(plain.error_history, compiled.error_history)).max() < 1e-10
    assert np.abs(plain.outputs - compiled.outputs).max() < 1e-10


@pytest.mark.slow
def test_arm_ilc_qp_run_compiled_equals_interpreted():
    overrides = [
        "plant.parameters.m2=1.45",
        "plant.parameters.fc=0.3",
        "controller.max_iterations=4",
    ]
    plain, compiled = run_both("configs/arm_ilc_qp.yaml", overrides)
    assert len(plain.error_history) == len(compiled.error_history) == 5
    assert np.abs(np.subtract(plain.error_history, compiled.error_history)).max() < 1e-10
    assert np.abs(plain.outputs - compiled.outputs).max() < 1e-10


def gcc_calls(monkeypatch) -> list[list[str]]:
    """Record the compiler calls that build a library (not ``gcc --version``)."""
    calls: list[list[str]] = []
    real = subprocess.run

    def recording(args, *rest, **kwargs):
        if "-shared" in args:
            calls.append(list(args))
        return real(args, *rest, **kwargs)

    monkeypatch.setattr(nonlinear.subprocess, "run", recording)
    return calls


def the_step():
    return van_der_pol().discretize(0.02, substeps=4)._linearisation_step


def check_equal(compiled: ca.Function, function: ca.Function) -> None:
    point = [np.array([0.3, -0.8]), np.array([1.1])]
    for got, want in zip(compiled.call(point), function.call(point), strict=True):
        assert np.abs(np.array(got) - np.array(want)).max() <= 1e-14


def test_cache_is_reused_without_compiling(cache_dir, monkeypatch):
    calls = gcc_calls(monkeypatch)
    function = the_step()
    check_equal(compiled_function(function), function)
    assert len(calls) == 1
    records = list(cache_dir.glob("*.json"))
    assert len(records) == 1 and json.loads(records[0].read_text())["casadi"] == ca.__version__
    fresh = the_step()  # a new Function with the same expression: the same key
    check_equal(compiled_function(fresh), fresh)
    assert len(calls) == 1
    model = van_der_pol()
    other = model.discretize(0.02, substeps=5)._linearisation_step  # another expression
    compiled_function(other)
    assert len(calls) == 2


def test_corrupt_library_is_rebuilt(cache_dir, monkeypatch):
    function = the_step()
    compiled_function(function)
    (library,) = cache_dir.glob("*.so")
    library.write_bytes(b"\x7fELF not a library")
    calls = gcc_calls(monkeypatch)
    check_equal(compiled_function(function), function)
    assert len(calls) == 1


def test_corrupt_record_is_rebuilt(cache_dir, monkeypatch):
    function = the_step()
    compiled_function(function)
    (record,) = cache_dir.glob("*.json")
    record.write_text("{not json")
    calls = gcc_calls(monkeypatch)
    check_equal(compiled_function(function), function)
    assert len(calls) == 1 and json.loads(record.read_text())["function"] == function.name()


def test_foreign_library_under_a_forged_record_is_rebuilt(cache_dir, monkeypatch, tmp_path):
    """A library of another expression with the same name, its record forged to carry the
    right key and the library's true digest: the check point exposes it."""
    function = the_step()
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    impostor = ca.Function(
        function.name(), [x, u], [2 * x, ca.SX.eye(2), ca.SX.zeros(2, 1), ca.SX.zeros(2, 2), x]
    )
    compiled_function(impostor, cache_dir=tmp_path / "elsewhere")
    (foreign_record,) = (tmp_path / "elsewhere").glob("*.json")
    foreign = json.loads(foreign_record.read_text())
    compiled_function(function)
    (record,) = cache_dir.glob("*.json")
    genuine = json.loads(record.read_text())
    shutil.copy(tmp_path / "elsewhere" / foreign["library"], cache_dir / foreign["library"])
    record.write_text(
        json.dumps({**genuine, "library": foreign["library"], "sha256": foreign["sha256"]})
    )
    calls = gcc_calls(monkeypatch)
    check_equal(compiled_function(function), function)
    assert len(calls) == 1


def test_no_compiler_is_one_line_naming_the_field(tmp_path, monkeypatch):
    data = yaml.safe_load(open("configs/pendulum_ilc_qp.yaml"))
    data["nominal"]["compile"] = True
    path = tmp_path / "compiled.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    monkeypatch.setenv("PATH", str(tmp_path / "no-compilers-here"))
    out = runner.invoke(app, ["validate", str(path)])
    assert out.exit_code == 2, out.output
    lines = [line for line in out.output.splitlines() if line.strip()]
    assert len(lines) == 1 and f"{path}: nominal.compile: no C compiler" in lines[0], out.output
    with pytest.raises(ValueError, match="^compile: no C compiler"):
        van_der_pol().discretize(0.02, compiled=True)


@pytest.mark.parametrize("part", ["nominal", "plant"])
@pytest.mark.parametrize("command", ["validate", "run"])
def test_a_compiler_that_fails_is_one_line_naming_the_field_before_any_trial(
    tmp_path, monkeypatch, part, command
):
    """A gcc that fails (here a script that prints an error and exits 1): the libraries are
    built when the model is, so validate and run both stop in one line naming the model's
    compile field, exit 2, with gcc's first error line; run writes no result folder."""
    data = yaml.safe_load(open("configs/pendulum_ilc_qp.yaml"))
    data[part]["compile"] = True
    path = tmp_path / "compiled.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    bin_folder = tmp_path / "bin"
    bin_folder.mkdir()
    gcc = bin_folder / "gcc"
    gcc.write_text("#!/bin/sh\necho 'model.c:1:1: error: a broken compiler' >&2\nexit 1\n")
    gcc.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_folder}:/usr/bin:/bin")
    monkeypatch.chdir(tmp_path)
    out = runner.invoke(app, [command, str(path), *(["-q"] if command == "run" else [])])
    assert out.exit_code == 2, out.output
    lines = [line for line in out.output.splitlines() if line.strip()]
    assert len(lines) == 1, out.output
    assert f"{part}.compile: gcc failed on the model" in lines[0], out.output
    assert "a broken compiler" in lines[0]
    assert not (tmp_path / "results").exists() or not any((tmp_path / "results").iterdir())


def test_a_cache_folder_others_may_write_is_refused(cache_dir):
    """Its libraries would run in this process: a group- or world-writable cache is refused
    (and through a config, one line naming the compile field: build.py)."""
    cache_dir.mkdir()
    cache_dir.chmod(0o777)
    with pytest.raises(RuntimeError, match="may be written by other users"):
        compiled_function(van_der_pol().discretize(0.02).F)
    cache_dir.chmod(0o700)
    compiled_function(van_der_pol().discretize(0.02).F)  # private again: used


def test_discrete_ode_default_is_interpreted():
    model = van_der_pol().discretize(0.02, substeps=4)
    assert isinstance(model, DiscreteOde) and not model.compiled
    assert model._numeric("F").is_a("SXFunction")  # CasADi's virtual machine, no library
