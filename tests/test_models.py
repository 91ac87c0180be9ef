"""Discretisation, simulation and the lifted operator (paper eq. 11-18)."""

import numpy as np
import pytest

from ilctrack.core.models import StateSpace
from ilctrack.core.signals import error_norm, lift, time_reverse, unlift
from ilctrack.paper.configs import ACTUAL, NOMINAL
from tests.conftest import random_plant


def as_ss(model: dict) -> StateSpace:
    return StateSpace(*(np.asarray(model[k], dtype=float) for k in "ABC"))


def test_zoh_matches_the_closed_form_of_a_double_integrator():
    # A^2 = 0, so expm(A dt) = I + A dt and int_0^dt expm(A s) ds B = (dt I + A dt^2 / 2) B.
    dt = 0.1
    for model in (NOMINAL, ACTUAL):
        ss = as_ss(model)
        d = ss.discretize(dt)
        np.testing.assert_allclose(d.A, np.eye(4) + ss.A * dt, atol=1e-15)
        np.testing.assert_allclose(d.B, (dt * np.eye(4) + ss.A * dt**2 / 2) @ ss.B, atol=1e-15)


def test_zoh_equals_the_integrated_ode_for_a_random_plant():
    # Zero-order hold by its definition: integrate dx/dt = A x + B u over one dt with u
    # held, from each unit state (columns of A_d) and each unit input (columns of B_d)
    from scipy.integrate import solve_ivp

    rng = np.random.default_rng(1)
    ss = as_ss(random_plant(rng, 5, 2, 3))
    dt = 0.05
    d = ss.discretize(dt)

    def flow(x0, u):
        rhs = lambda t, x: ss.A @ x + ss.B @ u  # noqa: E731
        return solve_ivp(rhs, (0.0, dt), x0, method="DOP853", rtol=1e-13, atol=1e-15).y[:, -1]

    A_d = np.column_stack([flow(np.eye(5)[i], np.zeros(2)) for i in range(5)])
    B_d = np.column_stack([flow(np.zeros(5), np.eye(2)[j]) for j in range(2)])
    np.testing.assert_allclose(d.A, A_d, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(d.B, B_d, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize(
    "n,m,p,dt", [(4, 2, 2, 0.1), (3, 1, 1, 1e-4), (7, 3, 2, 0.37), (1, 1, 1, 2.0)]
)
def test_zoh_is_bit_for_bit_scipy_cont2discrete(n, m, p, dt):
    # discretize no longer goes through scipy.signal (0.6-0.9 s to import); it must give
    # the very numbers cont2discrete gave, so that no result of the suite moves.
    import scipy.signal

    rng = np.random.default_rng(7 * n + m)
    ss = as_ss(random_plant(rng, n, m, p))
    D = np.zeros((p, m))
    Ad, Bd, Cd, _, _ = scipy.signal.cont2discrete((ss.A, ss.B, ss.C, D), dt, "zoh")
    d = ss.discretize(dt)
    assert np.array_equal(d.A, Ad) and np.array_equal(d.B, Bd) and np.array_equal(d.C, Cd)
    assert d.dt == dt


def test_loading_configs_and_laws_does_not_import_scipy_signal():
    import subprocess
    import sys

    code = (
        "import sys\nfrom ilctrack.config.load import validate\n"
        "from ilctrack.experiment.build import build_experiment\n"
        "from ilctrack.paper.configs import paper_config\n"
        "build_experiment(validate(paper_config('ilc_qp'), 'x'))\n"
        "assert 'scipy.signal' not in sys.modules, 'scipy.signal imported'\n"
        "assert 'matplotlib' not in sys.modules, 'matplotlib imported'\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_zoh_of_the_paper_models_is_bit_for_bit_cont2discrete():
    """discretize repeats cont2discrete's operations without importing scipy.signal (slow to
    import): the paper's numbers keep their rounding."""
    import scipy.signal

    rng = np.random.default_rng(1216)
    plants = [(M["A"], M["B"], M["C"]) for M in (ACTUAL, NOMINAL)]
    for n, m, p in ((1, 1, 1), (3, 2, 1), (7, 3, 4)):
        plants.append((rng.normal(size=(n, n)), rng.normal(size=(n, m)), rng.normal(size=(p, n))))
    for A, B, C in plants:
        for dt in (1e-4, 0.1, 0.37):
            A, B, C = (np.asarray(M, dtype=float) for M in (A, B, C))
            Ad, Bd, Cd, _, _ = scipy.signal.cont2discrete(
                (A, B, C, np.zeros((C.shape[0], B.shape[1]))), dt, "zoh"
            )
            ours = StateSpace(A=A, B=B, C=C).discretize(dt)
            np.testing.assert_array_equal(ours.A, Ad)
            np.testing.assert_array_equal(ours.B, Bd)
            np.testing.assert_array_equal(ours.C, Cd)


@pytest.mark.parametrize("n,m,p", [(4, 2, 2), (3, 1, 1), (6, 3, 2), (5, 2, 4)])
def test_lifted_operator_equals_simulation(n, m, p):
    rng = np.random.default_rng(n * 100 + m * 10 + p)
    d = as_ss(random_plant(rng, n, m, p)).discretize(0.1)
    N = 60
    u = rng.normal(size=(N, m))
    x0 = rng.normal(size=n)
    _, y = d.simulate(u, x0)
    Y = d.lifted(N) @ lift(u) + lift(d.free_response(x0, N))  # paper eq. 14
    np.testing.assert_allclose(Y, lift(y), rtol=1e-12, atol=1e-12)


def test_paper_markov_parameters_have_the_closed_form():
    # C A_d^k B_d = gain (k + 1/2) dt^2 I for the double integrator with velocity gain.
    dt, N = 0.1, 100
    for gain, model in ((1.0, NOMINAL), (0.8, ACTUAL)):
        markov = as_ss(model).discretize(dt).markov_parameters(N)
        k = np.arange(N)[:, None, None]
        np.testing.assert_allclose(markov, gain * (k + 0.5) * dt**2 * np.eye(2), atol=1e-15)
    G_n = as_ss(NOMINAL).discretize(dt).lifted(N)
    G_a = as_ss(ACTUAL).discretize(dt).lifted(N)
    np.testing.assert_allclose(G_a, 0.8 * G_n, atol=1e-15)


def test_lifted_operator_is_block_lower_triangular():
    d = as_ss(NOMINAL).discretize(0.1)
    G = d.lifted(10)
    assert G.shape == (20, 20)
    assert np.all(np.triu(G, 1)[np.triu_indices(20, 2)] == 0)
    np.testing.assert_allclose(G[:2, :2], d.C @ d.B)


def test_signal_helpers():
    u = np.arange(12.0).reshape(6, 2)
    assert lift(u).tolist() == [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]  # time-major
    np.testing.assert_array_equal(unlift(lift(u), 2), u)
    np.testing.assert_array_equal(time_reverse(u)[0], u[-1])
    e = np.array([[3.0, -4.0], [0.0, 0.0]])
    assert error_norm(e, "inf") == 4.0
    assert error_norm(e, "2") == 5.0
    assert error_norm(e, "rms") == pytest.approx(np.sqrt(25 / 4))
