"""ILC-PD (Arimoto P/PD-type ILC) against an independent implementation of its law:

    u_{k+1}[t] = u_k[t] + kp e_k[t] + kd (e_k[t] - e_k[t-1]),   e_k[-1] = 0,

with e_k[t] the error at (t+1) dt. The reference here loops over samples and simulates
the plant from its own discretisation; it shares no code with the law or the runner.
"""

import numpy as np
import pytest
import scipy.linalg
from typer.testing import CliRunner

from ilctrack.cli.app import app
from ilctrack.criterion.contraction import check_contraction
from ilctrack.experiment.runner import run_experiment
from tests.conftest import make_config, random_plant


def zoh(model: dict, dt: float):
    """Exact ZOH from the block exponential (Van Loan), apart from ilctrack.core.models."""
    A, B, C = (np.asarray(model[k], dtype=float) for k in "ABC")
    n, m = B.shape
    block = scipy.linalg.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * dt)
    return block[:n, :n], block[:n, n:], C


def simulate(model, dt, u, x0):
    Ad, Bd, C = zoh(model, dt)
    x, y = np.asarray(x0, dtype=float), []
    for uk in u:
        x = Ad @ x + Bd @ uk
        y.append(C @ x)
    return np.array(y)


def gain(g, m, p):
    return float(g) * np.eye(m, p) if np.isscalar(g) else np.asarray(g, dtype=float)


def pd_reference(plant, dt, r, u0, x0, kp, kd, updates):
    """The law of the module docstring, written sample by sample."""
    m, p = u0.shape[1], r.shape[1]
    Kp, Kd = gain(kp, m, p), gain(kd, m, p)
    u, inputs, errors = u0.copy(), [], []
    for _ in range(updates + 1):
        e = r - simulate(plant, dt, u, x0)
        inputs.append(u.copy())
        errors.append(np.abs(e).max())
        nxt = u.copy()
        for t in range(len(u)):
            before = e[t - 1] if t > 0 else np.zeros(p)
            nxt[t] = u[t] + Kp @ e[t] + Kd @ (e[t] - before)
        u = nxt
    return np.array(inputs), errors


def pd_config(*overrides, **top):
    """The paper's setup (or ``top`` changes) with an ilc_pd controller."""
    controller = {"kind": "ilc_pd", "kp": 0.0, "tolerance": 0.01, "norm": "inf"}
    return make_config("ilc_qp", *overrides, controller=controller, **top)


def check_against_reference(cfg, plant, updates):
    result = run_experiment(cfg)
    assert len(result.error_history) == updates + 1, result.status
    inputs, errors = pd_reference(
        plant,
        cfg.dt,
        result.reference,
        result.inputs[0],
        cfg.initial_state(),
        cfg.controller.kp,
        cfg.controller.kd,
        updates,
    )
    np.testing.assert_allclose(result.error_history, errors, rtol=1e-9)
    scale = np.abs(inputs).max()
    assert np.abs(result.inputs - inputs).max() < 1e-9 * scale
    assert result.plant_trials == updates + 1  # one trial per update, no extra experiment
    return result


def test_ilc_pd_on_the_papers_setup_is_the_law():
    cfg = pd_config("controller.kp=0.5", "controller.kd=5", "controller.max_iterations=15")
    from ilctrack.paper.configs import ACTUAL

    check_against_reference(cfg, ACTUAL, 15)


def test_the_shipped_config_runs_its_documented_course():
    # configs/ilc_pd.yaml: D-type on the paper's plant; the error grows first, then falls.
    from ilctrack.config.load import load_config

    result = run_experiment(load_config("configs/ilc_pd.yaml"))
    history = np.asarray(result.error_history)
    assert history.max() > 2 * history[0]  # the transient the docs describe
    assert history[-1] < 0.05 * history[0]  # and it learns


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ilc_pd_on_random_siso_plants_with_mismatch(seed):
    rng = np.random.default_rng(seed)
    plant = random_plant(rng, 3, 1, 1)
    nominal = random_plant(rng, 3, 1, 1)  # a PD law never reads it
    N = 40
    cfg = pd_config(
        "controller.init=zeros",
        f"controller.kp={0.2 + rng.random():.3f}",
        f"controller.kd={rng.random():.3f}",
        "controller.max_iterations=8",
        "controller.divergence_factor=1e12",
        "controller.growth_window=0",  # the reference runs every update
        "duration=4.0",
        plant=plant,
        nominal=nominal,
        x0=[0.1, -0.2, 0.05],
        reference={
            "kind": "samples",
            "values": np.sin(0.2 * np.arange(1, N + 1))[:, None].tolist(),
        },
    )
    check_against_reference(cfg, plant, 8)


def test_ilc_pd_with_matrix_gains_on_a_non_square_plant():
    # 3 inputs, 2 outputs: kp and kd are 3 x 2 matrices
    rng = np.random.default_rng(7)
    plant = random_plant(rng, 4, 3, 2)
    kp = rng.normal(scale=0.3, size=(3, 2)).round(3).tolist()
    kd = rng.normal(scale=0.3, size=(3, 2)).round(3).tolist()
    cfg = pd_config(
        "controller.init=zeros",
        f"controller.kp={kp}",
        f"controller.kd={kd}",
        "controller.max_iterations=6",
        "controller.divergence_factor=1e12",
        "controller.growth_window=0",  # the reference runs every update
        "duration=3.0",
        plant=plant,
        nominal=plant,
        x0=None,
        reference={"kind": "samples", "values": rng.normal(size=(30, 2)).round(3).tolist()},
    )
    check_against_reference(cfg, plant, 6)


def test_check_contraction_states_the_pd_laws_operator_and_it_predicts_the_run():
    cfg = pd_config("controller.kp=0.5", "controller.kd=5", "controller.max_iterations=10")
    report = check_contraction(cfg)
    # spectral radius of I - G_a L is that of its diagonal block I - D_a (kp + kd)
    Ad, Bd, C = zoh(cfg.plant.model_dump(), cfg.dt)
    D_a = C @ Bd
    block = np.eye(2) - D_a @ (5.5 * np.eye(2))
    assert report.law_operator.spectral_radius == pytest.approx(
        np.abs(np.linalg.eigvals(block)).max(), rel=1e-9
    )
    # e_{k+1} = (I - G_a L) e_k with L built here from the law's two gains
    N = cfg.steps
    markov = [C @ np.linalg.matrix_power(Ad, k) @ Bd for k in range(N)]
    G_a = np.block(
        [[markov[i - j] if i >= j else np.zeros((2, 2)) for j in range(N)] for i in range(N)]
    )
    L = np.kron(np.eye(N), 5.5 * np.eye(2)) - np.kron(np.eye(N, k=-1), 5 * np.eye(2))
    M = np.eye(2 * N) - G_a @ L
    assert report.law_operator.norm_2 == pytest.approx(np.linalg.norm(M, 2), rel=1e-9)
    result = run_experiment(cfg)
    e = (result.reference - result.outputs[0]).reshape(-1)
    for k in range(1, len(result.error_history)):
        e = M @ e
        assert result.error_history[k] == pytest.approx(np.abs(e).max(), rel=1e-8)


@pytest.mark.parametrize(
    "override,expected",
    [
        ("controller.kp=[[1, 0]]", "controller.kp: must be a scalar or ninputs x noutputs = 2x2"),
        ("controller.kd=[[1, 0], [0]]", "controller.kd: rows have different lengths"),
    ],
)
def test_bad_gains_are_one_line_naming_the_field(write_config, override, expected):
    from ilctrack.paper.configs import paper_config

    data = paper_config("ilc_qp")
    data["controller"] = {"kind": "ilc_pd", "kp": 1.0}
    result = CliRunner().invoke(app, ["validate", str(write_config(data)), "--set", override])
    assert result.exit_code == 2
    assert expected in result.output and len(result.output.strip().splitlines()) == 1


def test_a_scalar_gain_on_a_non_square_plant_is_refused(write_config):
    from ilctrack.paper.configs import paper_config

    data = paper_config("ilc_qp")
    del data["signals"]
    B3 = [[0, 0, 0], [1, 0, 1], [0, 0, 0], [0, 1, 1]]
    data["plant"]["B"] = data["nominal"]["B"] = B3
    data["controller"] = {"kind": "ilc_pd", "kp": 1.0, "init": "zeros"}
    result = CliRunner().invoke(app, ["validate", str(write_config(data))])
    assert result.exit_code == 2
    assert (
        "controller.kp: a scalar gain means kp I, which needs ninputs = noutputs" in result.output
    )
