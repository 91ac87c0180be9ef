"""Per-sample output bounds of ilc_constrained (issue 19, "Time-varying output bounds"):
``output_bounds: {band: [below, above]}`` about the reference or ``{file: bounds.csv}``.

Every solver path (DAQP dense, PIQP sparse, cvxpy with Clarabel, OSQP, SCS) against the
others and against the optimality conditions derived with numpy and NNLS alone, on random
plants and bounds that are not in the repo; the nominal prediction of every update inside
the bounds; the paper's setup with a band; refusals as one line with exit code 2; a bounds
file beside a config in another folder than the working directory."""

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.optimize
import yaml
from conftest import shipped
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.controllers.ilc_constrained import ConstrainedLaw, ILCConstrainedConfig
from ilctrack.core.models import DiscreteStateSpace
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.protocol import Trial
from ilctrack.core.signals import lift

runner = CliRunner()
SOLVERS = ["daqp", "sparse", "clarabel", "osqp", "scs"]
CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def write_bounds(path: Path, low: np.ndarray, high: np.ndarray, dt: float) -> Path:
    """The bounds file of ``read_bounds_file``: t, then low_j, high_j for every output j."""
    N, p = low.shape
    columns = ["t"] + [name for j in range(p) for name in (f"low_{j}", f"high_{j}")]
    data = np.column_stack(
        [dt * np.arange(1, N + 1)] + [c for j in range(p) for c in (low[:, j], high[:, j])]
    )
    lines = [",".join(columns)] + [",".join(map(repr, row)) for row in data.tolist()]
    path.write_text("\n".join(lines) + "\n")
    return path


def random_case(seed: int, n: int, m: int, p: int, N: int):
    """A random stable discrete plant and reference, a last trial (e, u, y) inside the box,
    and time-varying bounds (N, p) about y (so du = 0 is feasible) far narrower than the
    step a large error asks for."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= 0.9 / max(np.abs(np.linalg.eigvals(A)))
    dt = float(rng.uniform(0.01, 0.2))
    model = DiscreteStateSpace(A=A, B=rng.normal(size=(n, m)), C=rng.normal(size=(p, n)), dt=dt)
    limit = float(rng.uniform(0.5, 2.0))
    t = np.arange(N)[:, None]
    reference = np.sin(2 * np.pi * t / N * rng.uniform(0.5, 2.0, size=p))
    problem = TrackingProblem(
        nominal=model,
        reference=reference,
        x0=np.zeros(n),
        input_limits=(-limit, limit),
        representation="lifted",
    )
    u = rng.uniform(-0.5, 0.5, size=N * m) * limit
    G = model.lifted(N)
    y = G @ u + 0.01 * rng.normal(size=N * p)  # a measured output, not quite the model's
    spread = float(np.abs(y).max())
    # widths that vary with t and output: a slow wave plus noise, 2 % ... 35 % of |y|
    wave = np.abs(np.sin(np.pi * t / N * rng.uniform(1, 4, size=(2, p))[:, None, :]))
    widths = spread * (0.02 + 0.3 * wave + 0.03 * rng.uniform(size=(2, N, p)))
    low = y.reshape(N, p) - widths[0]
    high = y.reshape(N, p) + widths[1]
    e = 3 * spread * rng.normal(size=N * p)
    weights = {
        "Q": rng.uniform(0.5, 2.0, size=p).round(3).tolist(),
        "R": rng.uniform(1e-3, 1e-1, size=m).round(4).tolist(),
        "S": rng.uniform(0.0, 1e-2, size=m).round(4).tolist(),
    }
    return problem, weights, (low, high), (e, u, y)


def law(problem, solver, weights, bounds_file, **more) -> ConstrainedLaw:
    params = ILCConstrainedConfig(
        kind="ilc_constrained",
        init="zeros",
        solver=solver,
        output_bounds={"file": str(bounds_file)},
        **weights,
        **more,
    )
    return ConstrainedLaw(problem, params)


def kkt_certificate(H, f, K, lower, upper, du):
    """du re-derived from the optimality conditions alone (numpy and NNLS, no QP solver):
    on the rows du meets with equality (to 1e-7) the equality-constrained KKT system gives
    du, and H du + f = K_lower^T mu_lower - K_upper^T mu_upper with mu >= 0 certifies it.
    Returns (that du, the relative stationarity residual)."""
    value = K @ du
    at_upper = value > upper - 1e-7 * (1 + np.abs(upper))
    at_lower = value < lower + 1e-7 * (1 + np.abs(lower))
    A = np.vstack([K[at_upper], K[at_lower]])
    b = np.concatenate([upper[at_upper], lower[at_lower]])
    k, n = A.shape
    kkt = np.block([[H, A.T], [A, np.zeros((k, k))]])
    derived = np.linalg.lstsq(kkt, np.concatenate([-f, b]), rcond=None)[0][:n]
    gradient = H @ du + f
    signed = np.hstack([-K[at_upper].T, K[at_lower].T])
    _, residual = scipy.optimize.nnls(signed, gradient, maxiter=50 * max(k, 1))
    return derived, float(residual / max(1.0, np.abs(f).max()))


CASES = [  # (seed, nstates, ninputs, noutputs, N)
    (101, 3, 1, 1, 50),
    (102, 4, 2, 2, 35),
    (103, 5, 2, 3, 25),  # more outputs than inputs
    (104, 2, 3, 2, 20),  # more inputs than outputs
]


@pytest.mark.parametrize("seed, n, m, p, N", CASES)
def test_every_solver_meets_the_optimality_conditions_within_the_time_varying_bounds(
    seed, n, m, p, N, tmp_path
):
    problem, weights, (low, high), (e, u, y) = random_case(seed, n, m, p, N)
    bounds_file = write_bounds(tmp_path / "bounds.csv", low, high, problem.dt)
    solutions = {s: law(problem, s, weights, bounds_file)._solve(e, u, y, 1) for s in SOLVERS}
    # the QP by numpy: H = G^T Q G + R + S, f = S u - G^T Q e, rows [I; G] with bounds
    G = problem.nominal.lifted(N)
    q2, r2, s2 = (np.tile(weights[k], N) for k in ("Q", "R", "S"))
    H = G.T @ (q2[:, None] * G) + np.diag(r2 + s2)
    f = s2 * u - G.T @ (q2 * e)
    box_low, box_high = problem.input_limits
    K = np.vstack([np.eye(N * m), G])
    lower = np.concatenate([box_low - u, lift(low) - y])
    upper = np.concatenate([box_high - u, lift(high) - y])
    dense = solutions["daqp"]
    predicted = y + G @ dense
    at_high = int(np.sum(predicted > lift(high) - 1e-7))
    at_low = int(np.sum(predicted < lift(low) + 1e-7))
    assert at_high > 0 and at_low > 0, (at_high, at_low)  # both sides bind somewhere
    derived, stationarity = kkt_certificate(H, f, K, lower, upper, dense)
    assert np.abs(dense - derived).max() < 1e-6
    assert stationarity < 1e-6
    for solver, du in solutions.items():
        # measured from DAQP: sparse 3e-10 ... 2e-7, clarabel 2e-8 ... 3e-7, osqp and scs
        # 4e-14 ... 3e-10; bounds overstepped by at most 2e-10 (clarabel)
        assert np.abs(du - dense).max() < 1e-6, solver
        nxt = y + G @ du  # the nominal prediction inside the bounds, to the solver's tolerance
        assert np.all(nxt >= lift(low) - 1e-7) and np.all(nxt <= lift(high) + 1e-7), solver
        assert np.all(np.abs(u + du) <= box_high + 1e-7), solver


def test_constant_bounds_from_a_file_give_the_output_limits_run_bit_for_bit(tmp_path):
    # configs/constrained_rate.yaml has output_limits [-2.05, 1.05]: the same two numbers in
    # every row of a file are the same QP, so the same run to the last bit
    limits = shipped("constrained_rate")
    N, p = 100, 2
    bounds_file = write_bounds(
        tmp_path / "constant.csv", np.full((N, p), -2.05), np.full((N, p), 1.05), 0.1
    )
    from_file = shipped(
        "constrained_rate",
        "controller.output_limits=null",
        f"controller.output_bounds={{file: {bounds_file}}}",
    )
    from ilctrack.experiment.runner import run_experiment

    a, b = run_experiment(limits), run_experiment(from_file)
    assert a.error_history == b.error_history
    assert np.array_equal(a.inputs, b.inputs)
    np.testing.assert_array_equal(b.artifacts["output_low"], np.full((N, p), -2.05))
    assert "output_low" not in a.artifacts  # constant limits are the config's two numbers


def test_the_band_is_the_reference_minus_below_to_plus_above_per_output():
    problem, weights, _, (e, u, y) = random_case(111, 3, 2, 2, 30)
    params = ILCConstrainedConfig(
        kind="ilc_constrained",
        init="zeros",
        output_bounds={"band": [[0.1, 0.25], 0.05]},
        **weights,
    )
    built = ConstrainedLaw(problem, params)
    r = problem.reference
    low, high = (b.reshape(30, 2) for b in built.output_bounds)
    np.testing.assert_array_equal(low[:, 0], r[:, 0] - 0.1)
    np.testing.assert_array_equal(low[:, 1], r[:, 1] - 0.25)
    np.testing.assert_array_equal(high, r + 0.05)


def _band_run(S: float, band: float | None):
    from ilctrack.experiment.runner import run_experiment

    sets = [f"controller.S={S}", "controller.init=zeros"]
    if band is not None:
        sets.append(f"controller.output_bounds={{band: [{band}, {band}]}}")
    cfg = shipped("constrained", *sets)
    return cfg, run_experiment(cfg)


def test_a_band_on_the_papers_setup_holds_on_the_nominal_prediction_and_binds():
    # configs/constrained.yaml (box 0.9) with an input cost S = 0.1: unbanded the error
    # settles at 0.0965 (measured); a band of 0.06 about the path binds at every update
    _, free = _band_run(0.1, None)
    assert free.error_history[-1] == pytest.approx(0.0965, abs=5e-5)  # the README's figure
    cfg, result = _band_run(0.1, 0.06)
    from ilctrack.experiment.build import build_experiment

    G = build_experiment(cfg).problem.G.matrix
    r = lift(result.reference)
    low, high = lift(result.artifacts["output_low"]), lift(result.artifacts["output_high"])
    np.testing.assert_allclose(low, r - 0.06, rtol=0, atol=1e-15)
    np.testing.assert_allclose(high, r + 0.06, rtol=0, atol=1e-15)
    for k in range(len(result.error_history) - 1):  # alpha = 1: u_{k+1} = u_k + du
        du = lift(result.inputs[k + 1] - result.inputs[k])
        predicted = lift(result.outputs[k]) + G @ du
        assert np.all(predicted >= low - 1e-8)
        assert np.all(predicted <= high + 1e-8)
        binding = np.sum(predicted > high - 1e-7) + np.sum(predicted < low + 1e-7)
        assert binding > 0, k
    # at the fixed point du = 0 the prediction is the measured output itself: the plant's
    # error ends inside the band (measured 0.06 + 2e-14), below the unbanded 0.0965
    assert 0.0595 <= result.error_history[-1] <= 0.06 + 1e-9


def _base_config(tmp_path: Path, controller: dict) -> Path:
    data = yaml.safe_load((CONFIGS / "constrained.yaml").read_text())
    data["controller"].update(controller, max_iterations=2)
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


BAD_FILES = [
    # (what the file holds, words the one line must contain)
    ("t,low_x,high_x\n0.1,0,1\n", "columns t,low_x,high_x"),
    ("t,low_x,high_y,low_y,high_x\n", "columns low_x,high_y for output 0: expected a pair"),
    (
        "t,low_x,high_x,low_y,high_y\n"
        + "".join(f"{0.1 * k:.1f},-1,1,-1,1\n" for k in range(1, 100)),
        "99 samples, expected N = 100",
    ),
    (
        "t,low_x,high_x,low_y,high_y\n"
        + "".join(f"{0.1 * k:.1f},-1,1,-1,{'nan' if k == 7 else 1}\n" for k in range(1, 101)),
        "line 8: a value is not finite",
    ),
    (
        "t,low_x,high_x,low_y,high_y\n"
        + "".join(f"{0.1 * k:.1f},{'2' if k == 5 else '-1'},1,-1,1\n" for k in range(1, 101)),
        "line 6: low_x = 2 > high_x = 1",
    ),
    (
        "t,low_x,high_x,low_y,high_y\n"
        + "".join(f"{0.2 * k:.1f},-1,1,-1,1\n" for k in range(1, 101)),
        "line 2: t = 0.2, expected 0.1",
    ),
]


@pytest.mark.parametrize("content, words", BAD_FILES)
def test_a_bad_bounds_file_is_one_line_naming_the_field_and_line_exit_2(tmp_path, content, words):
    (tmp_path / "bounds.csv").write_text(content)
    config = _base_config(tmp_path, {"output_bounds": {"file": "bounds.csv"}})
    result = runner.invoke(app, ["validate", str(config)])
    assert result.exit_code == 2, result.output
    line = result.output.strip()
    assert "\n" not in line and "Traceback" not in line
    assert "controller.output_bounds.file" in line and words in line, line
    assert str(tmp_path / "bounds.csv") in line


BAD_SETTINGS = [
    (
        {"output_bounds": {"band": [0.1, 0.1]}, "output_limits": [-2, 2]},
        "controller.output_bounds: give output_limits",
    ),
    (
        {"output_bounds": {"band": [0.1, 0.1], "file": "b.csv"}},
        "controller.output_bounds: give one of band or file, got both",
    ),
    ({"output_bounds": {}}, "controller.output_bounds: give one of band or file, got neither"),
    (
        {"output_bounds": {"band": [0.1, -0.01]}},
        "controller.output_bounds.band: above must be >= 0",
    ),
    (
        {"output_bounds": {"band": [[0.1, 0.2, 0.3], 0.1]}},
        "controller.output_bounds.band: below has 3 values",
    ),
    ({"output_bounds": {"band": [0.1]}}, "controller.output_bounds.band: must have 2 entries"),
    ({"output_bounds": {"file": "nowhere.csv"}}, "controller.output_bounds.file: cannot read"),
]


@pytest.mark.parametrize("controller, words", BAD_SETTINGS)
def test_bad_output_bounds_are_one_line_exit_2(tmp_path, controller, words):
    config = _base_config(tmp_path, controller)
    for command in (
        ["validate", str(config)],
        ["run", str(config), "--results-dir", str(tmp_path / "r")],
    ):
        result = runner.invoke(app, command)
        assert result.exit_code == 2, result.output
        line = result.output.strip()
        assert "\n" not in line and "Traceback" not in line
        assert words in line, line
    assert not (tmp_path / "r").exists() or not any((tmp_path / "r").iterdir())


def test_a_non_finite_band_is_refused():
    with pytest.raises(ValueError, match="finite"):
        ILCConstrainedConfig(kind="ilc_constrained", output_bounds={"band": [float("inf"), 0.1]})


@pytest.fixture
def elsewhere(tmp_path, monkeypatch):
    """configs/ holds a config and its bounds file (named relative to it); the working
    directory is another folder."""
    folder = tmp_path / "configs"
    folder.mkdir()
    t = 0.1 * np.arange(1, 101)[:, None]  # N = 100
    # a funnel: wide at the start, 0.05 about the circle's centre line after 3 s
    width = 0.05 + 2.0 * np.exp(-t)
    from ilctrack.experiment.build import build_experiment

    r = build_experiment(shipped("constrained")).problem.reference  # the paper's circle
    write_bounds(folder / "funnel.csv", r - width, r + width, 0.1)
    data = yaml.safe_load((CONFIGS / "constrained.yaml").read_text())
    data["controller"].update(
        output_bounds={"file": "funnel.csv"}, S=0.1, init="zeros", max_iterations=3
    )
    (folder / "funnel.yaml").write_text(yaml.safe_dump(data))
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    return folder, r - width, r + width


def test_a_bounds_file_beside_the_config_works_from_another_working_directory(elsewhere, tmp_path):
    folder, low, high = elsewhere
    assert not (Path.cwd() / "funnel.csv").exists()
    config = folder / "funnel.yaml"
    assert runner.invoke(app, ["validate", str(config)]).exit_code == 0
    result = runner.invoke(
        app, ["run", str(config), "--json", "-q", "--results-dir", str(tmp_path / "r")]
    )
    assert result.exit_code == 0, result.output
    run = json.loads(result.stdout)
    assert run["metrics"]["status"] == "max_iterations"
    out = Path(run["folder"])
    kept = yaml.safe_load((out / "config.yaml").read_text())
    assert kept["controller"]["output_bounds"]["file"] == str((folder / "funnel.csv").resolve())
    with np.load(out / "trials.npz") as trials:  # the bounds as read, beside the trials
        np.testing.assert_array_equal(trials["output_low"], low)
        np.testing.assert_array_equal(trials["output_high"], high)
    assert runner.invoke(app, ["run", "--check", str(out)]).exit_code == 0
    # a session copies the file in and reads its copy
    session = tmp_path / "session"
    started = runner.invoke(app, ["learn", "init", str(config), "--session", str(session), "-q"])
    assert started.exit_code == 0, started.output
    written = yaml.safe_load((session / "config.yaml").read_text())
    copied = written["controller"]["output_bounds"]["file"]
    assert not Path(copied).is_absolute()
    assert (session / copied).read_text() == (folder / "funnel.csv").read_text()


@pytest.mark.parametrize("solver", ["daqp", "sparse", "clarabel"])
def test_every_update_of_a_mismatched_run_predicts_inside_the_bounds(solver, tmp_path):
    # a random plant (not the nominal model: 1.3 times its B) learning under a file of
    # bounds; every update's y_k + G du inside them, whatever the plant did
    problem, weights, (low, high), _ = random_case(121, 3, 2, 2, 30)
    model = problem.nominal
    # bounds about the reference this time, so the learning has to stay in a tube
    r = problem.reference
    low, high = r - 0.05 - 0.3 * np.abs(np.cos(np.arange(30) / 7))[:, None], r + 0.08
    bounds_file = write_bounds(tmp_path / "tube.csv", low, high, problem.dt)
    problem = TrackingProblem(
        nominal=model,
        reference=r,
        x0=np.zeros(3),
        input_limits=(-50.0, 50.0),
        representation="lifted",
    )
    # an input cost: the unbounded optimum misses r by up to 0.29 (numpy), past the tube
    weights["S"] = [5.0, 5.0]
    built = law(problem, solver, weights, bounds_file, alpha=0.7)
    actual = DiscreteStateSpace(A=model.A, B=1.3 * model.B, C=model.C, dt=model.dt)
    G, Ga = model.lifted(30), actual.lifted(30)
    u, state = np.zeros((30, 2)), {"updates": 0}
    binding = []
    for _ in range(5):
        y = (Ga @ lift(u)).reshape(30, 2)
        update = built.update(state, Trial(u=u, y=y, e=r - y), ())
        du = lift(update.plan - u) / 0.7
        predicted = lift(y) + G @ du
        assert np.all(predicted >= lift(low) - 1e-7) and np.all(predicted <= lift(high) + 1e-7)
        binding.append(
            int(np.sum(predicted < lift(low) + 1e-7) + np.sum(predicted > lift(high) - 1e-7))
        )
        u, state = update.plan, update.state
    assert min(binding) > 0, binding


def test_a_band_narrower_than_the_box_allows_is_infeasible():
    # configs/constrained.yaml settles at max|e| = 0.0237 inside its box (README): a band of
    # 0.02 about the path cannot be met, and the run says so instead of stepping outside
    from ilctrack.experiment.runner import run_experiment

    result = run_experiment(shipped("constrained", "controller.output_bounds={band: [0.02, 0.02]}"))
    assert result.status == "solver_failed" and result.solver_status == "infeasible"


@pytest.mark.parametrize("attack", ["/dev/zero", "a FIFO without a writer", "a directory"])
def test_the_bounds_file_is_read_within_bounds(tmp_path, monkeypatch, attack):
    # read through ilctrack.core.csvio like every side file: refused before a byte is read
    import os

    from ilctrack.core import files

    monkeypatch.setattr(files, "DEADLINE_S", 0.5)
    if attack == "/dev/zero":
        path = Path("/dev/zero")
    elif attack == "a directory":
        path = tmp_path
    else:
        path = tmp_path / "fifo.csv"
        os.mkfifo(path)
    config = _base_config(tmp_path, {"output_bounds": {"file": str(path)}})
    result = runner.invoke(app, ["validate", str(config)])
    assert result.exit_code == 2, result.output
    line = result.output.strip()
    assert "\n" not in line and line.startswith(f"error: {config}: controller.output_bounds.file: ")
