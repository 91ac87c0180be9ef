"""The simulated lifted operator (ilctrack.core.operators.SimulatedLifted) against the dense G of
eq. 17, the block simulation against the plain recursion, and the operator path end to end."""

import numpy as np
import pytest

from ilctrack.core.models import SHORT, DiscreteStateSpace, StateSpace, propagate
from ilctrack.core.operators import DenseLifted, SimulatedLifted, lifted_operator
from ilctrack.core.solve import SolverFailure
from ilctrack.experiment.build import FULL_HISTORY_BYTES, build_experiment
from ilctrack.experiment.runner import run_experiment
from tests.conftest import make_config, random_plant


def loop(A, B, u, x0):
    x = np.empty((len(u) + 1, len(x0)))
    x[0] = x0
    for k in range(len(u)):
        x[k + 1] = A @ x[k] + B @ u[k]
    return x


def rel(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


def random_model(seed, n, m, p, dt=0.05) -> DiscreteStateSpace:
    plant = random_plant(np.random.default_rng(seed), n, m, p)
    A, B, C = (np.asarray(plant[k], dtype=float) for k in "ABC")
    return StateSpace(A, B, C).discretize(dt)


@pytest.mark.parametrize("N", [1, 2, 37, 100, SHORT, SHORT + 1, 1000, 3001, 5000, 70_000])
def test_block_propagation_equals_the_recursion(N):
    # up to SHORT: the plain loop itself; above: blocks, their starts in blocks again past
    # SHORT blocks (5000: two levels, 70,000: three)
    rng = np.random.default_rng(N)
    model = random_model(N, 5, 2, 3)
    u, x0 = rng.normal(size=(N, 2)), rng.normal(size=5)
    assert rel(propagate(model.A, model.B, u, x0), loop(model.A, model.B, u, x0)) <= 1e-12
    # a second trial of the same model, other inputs
    u2, x2 = rng.normal(size=(N, 2)), rng.normal(size=5)
    assert rel(propagate(model.A, model.B, u2, x2), loop(model.A, model.B, u2, x2)) <= 1e-12


def test_short_propagation_of_the_papers_plant_and_of_large_models():
    from ilctrack.paper.configs import ACTUAL

    A, B, C = (np.asarray(ACTUAL[k], dtype=float) for k in "ABC")
    paper = StateSpace(A, B, C).discretize(0.1)
    rng = np.random.default_rng(11)
    for model, N in (
        (paper, 100),
        (random_model(3, 60, 5, 2), 200),
        (random_model(4, 3, 1, 1), 256),
    ):
        # the paper's plant, a large model and the longest short trial
        m, n = model.ninputs, model.nstates
        for _ in range(3):
            u, x0 = 3 * rng.normal(size=(N, m)), rng.normal(size=n)
            assert rel(propagate(model.A, model.B, u, x0), loop(model.A, model.B, u, x0)) <= 1e-12
            _, y = model.simulate(u, x0)
            assert rel(y, loop(model.A, model.B, u, x0)[1:] @ model.C.T) <= 1e-12


def test_short_propagation_is_the_plain_loop_bit_for_bit():
    # up to SHORT the recursion must give the loop's very bits (ILC-MF's count of updates
    # moves with the last bit, models.SHORT): random sizes, C- and F-ordered and transposed
    # matrices (the adjoint runs A^T, C^T), with and without a start state
    rng = np.random.default_rng(2026)
    for case in range(120):
        n, m = int(rng.integers(1, 9)), int(rng.integers(1, 5))
        N = int(rng.integers(0, SHORT + 1))
        A, B = 0.4 * rng.normal(size=(n, n)), rng.normal(size=(n, m))
        if case % 3 == 1:
            A, B = np.asfortranarray(A), np.asfortranarray(B)
        elif case % 3 == 2:
            A, B = A.T, rng.normal(size=(m, n)).T
        u, x0 = rng.normal(size=(N, m)), rng.normal(size=n) * (case % 2)
        np.testing.assert_array_equal(propagate(A, B, u, x0), loop(A, B, u, x0))


def test_the_papers_model_free_run_is_the_plain_loops_bit_for_bit(monkeypatch):
    # the paper's ILC-MF run (hundreds of trials, rounding amplified by its Barzilai-Borwein
    # steps) with the simulation as it is and with the plain loop in its place: the same
    # count, the same errors, every trial's output equal to the last bit
    from ilctrack.config.load import validate
    from ilctrack.core import models
    from ilctrack.paper.configs import paper_config

    cfg = validate(paper_config("ilc_mf"), "ilc_mf")
    fast = run_experiment(cfg)

    def plain(A, B, u, x):
        for k in range(len(u)):
            x[k + 1] = A @ x[k] + B @ u[k]

    monkeypatch.setattr(models, "_recursion", plain)
    slow = run_experiment(cfg)
    assert fast.iterations == slow.iterations and fast.status == slow.status
    np.testing.assert_array_equal(fast.error_history, slow.error_history)
    np.testing.assert_array_equal(np.asarray(fast.outputs), np.asarray(slow.outputs))


def test_markov_parameters_by_doubling_equal_the_recursion():
    model = random_model(7, 4, 2, 2)
    N = 1000
    reference = np.empty((N, 2, 2))
    AkB = model.B
    for k in range(N):
        reference[k] = model.C @ AkB
        AkB = model.A @ AkB
    assert rel(model.markov_parameters(N), reference) <= 1e-12


@pytest.mark.parametrize(("seed", "m", "p", "N"), [(1, 2, 2, 600), (2, 1, 1, 1500), (3, 3, 2, 400)])
def test_simulated_operator_equals_the_dense_matrix(seed, m, p, N):
    model = random_model(seed, 4, m, p)
    dense, simulated = DenseLifted(model, N), SimulatedLifted(model, N)
    rng = np.random.default_rng(seed)
    u, v = rng.normal(size=N * m), rng.normal(size=N * p)
    assert rel(simulated.matvec(u), dense.matvec(u)) <= 1e-9
    assert rel(simulated.rmatvec(v), dense.rmatvec(v)) <= 1e-9


def test_inverse_system_solve_equals_the_dense_solve_on_the_paper_model():
    problem = build_experiment(make_config("ilc_qp", "dt=0.01", "duration=10.0")).problem
    model, N = problem.nominal, 1000
    dense, simulated = DenseLifted(model, N), SimulatedLifted(model, N)
    e = np.random.default_rng(0).normal(size=2 * N)
    assert rel(simulated.solve(e), dense.solve(e)) <= 1e-9
    assert rel(simulated.matvec(simulated.solve(e)), e) <= 1e-9


def test_inverse_of_a_model_with_an_outside_zero_is_refused():
    """y_{k+1} = u_k + 3 u_{k-1}: a zero at z = -3, so the inverse grows like 3^k."""
    model = DiscreteStateSpace(
        A=np.array([[0.0, 0.0], [1.0, 0.0]]),
        B=np.array([[1.0], [0.0]]),
        C=np.array([[1.0, 3.0]]),
        dt=1.0,
    )
    G = SimulatedLifted(model, 500)
    assert G.inverse_growth == pytest.approx(3.0)
    with pytest.raises(SolverFailure, match="inverse system grows"):
        G.solve(np.ones(500))


def test_normal_solve_agrees_between_representations():
    model = random_model(5, 3, 2, 2)
    N = 300
    dense, simulated = DenseLifted(model, N), SimulatedLifted(model, N)
    v = np.random.default_rng(1).normal(size=2 * N)
    x = simulated.normal_solve(v, q=2.0, r=0.5)
    assert rel(x, dense.normal_solve(v, q=2.0, r=0.5)) <= 1e-8


def test_representation_picks_the_operator():
    auto = build_experiment(make_config("ilc_qp", "controller.init=zeros")).problem
    assert isinstance(auto.G, DenseLifted)
    forced = build_experiment(
        make_config("ilc_qp", "controller.init=zeros", "nominal.representation=operator")
    ).problem
    assert isinstance(forced.G, SimulatedLifted)
    big = build_experiment(make_config("ilc_qp", "controller.init=zeros", "dt=0.001")).problem
    assert isinstance(big.G, SimulatedLifted)  # N = 10,000 > MAX_LIFTED / 2
    with pytest.raises(ValueError, match="nominal.representation"):
        build_experiment(
            make_config(
                "ilc_qp", "controller.init=zeros", "dt=0.001", "nominal.representation=lifted"
            )
        )
    assert lifted_operator(auto.nominal, 50, "operator").shape == (100, 100)


def test_ilc_qp_runs_the_same_on_both_representations():
    common = ("controller.init=zeros", "dt=0.02", "controller.max_iterations=5")
    lifted = run_experiment(make_config("ilc_qp", *common, "nominal.representation=lifted"))
    operator = run_experiment(make_config("ilc_qp", *common, "nominal.representation=operator"))
    assert operator.status == lifted.status
    assert operator.error_history == pytest.approx(lifted.error_history, rel=1e-9, abs=1e-12)
    assert rel(operator.inputs, lifted.inputs) <= 1e-9


def test_long_runs_keep_the_first_and_last_trial():
    cfg = make_config(
        "ilc_qp", "controller.init=zeros", "dt=0.001", "controller.max_iterations=300"
    )
    experiment = build_experiment(cfg)
    assert experiment.history_bytes() > FULL_HISTORY_BYTES
    assert not experiment.keep_all_trials
    result = run_experiment(cfg)
    K = len(result.error_history)
    assert K > 2
    assert result.trials_kept == (0, K - 1) and result.inputs.shape[0] == 2
    short = run_experiment(make_config("ilc_qp", "controller.init=zeros"))
    assert short.trials_kept is None and len(short.inputs) == len(short.error_history)


def test_the_lifted_operators_work_as_scipy_linear_operators():
    # G @ u, G.T @ v, svds(G) and scipy's solvers take every lifted G as it is, dense,
    # simulated or LTV (here an LTV model that does not vary, so its G is the LTI one), and
    # G.as_linear_operator() is a scipy LinearOperator with the same products; checked
    # against the dense lifted matrix of a random plant
    import scipy.sparse.linalg as spla

    from ilctrack.core.ltv import LTVModel, SimulatedLTVLifted
    from ilctrack.core.models import StateSpace
    from ilctrack.core.operators import DenseLifted, SimulatedLifted
    from tests.conftest import random_plant

    rng = np.random.default_rng(11)
    raw = random_plant(rng, 4, 2, 3)
    A, B, C = (np.asarray(raw[k], dtype=float) for k in "ABC")
    model = StateSpace(A=A, B=B, C=C).discretize(0.05)
    N = 30
    G = model.lifted(N)
    u, v = rng.normal(size=G.shape[1]), rng.normal(size=G.shape[0])
    ltv = LTVModel(
        A=np.repeat(model.A[None], N, 0),
        B=np.repeat(model.B[None], N, 0),
        C=np.repeat(model.C[None], N, 0),
    )
    for op in (DenseLifted(model, N), SimulatedLifted(model, N), SimulatedLTVLifted(ltv)):
        linear = op.as_linear_operator()
        assert isinstance(linear, spla.LinearOperator) and linear.shape == op.shape == G.shape
        U = rng.normal(size=(G.shape[1], 3))
        for product in (op @ u, linear @ u, linear.matvec(u)):
            np.testing.assert_allclose(product, G @ u, rtol=1e-10, atol=1e-12)
        for product in (op.T @ v, linear.T @ v, linear.rmatvec(v)):
            np.testing.assert_allclose(product, G.T @ v, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(op @ U, G @ U, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(linear.H @ (G @ U), G.T @ (G @ U), rtol=1e-10, atol=1e-12)
        for taken in (op, linear):  # svds wraps op itself (shape, matvec, rmatvec)
            sigma = spla.svds(taken, k=1, return_singular_vectors=False)[0]
            assert sigma == pytest.approx(np.linalg.norm(G, 2), rel=1e-8)
        du = spla.lsqr(op, G @ u, atol=1e-14, btol=1e-14)[0]
        np.testing.assert_allclose(G @ du, G @ u, rtol=1e-8, atol=1e-10)


def test_the_toeplitz_norm_estimate_is_the_largest_singular_value():
    # ARPACK on the FFT products against the dense SVD of the lifted block Toeplitz matrix
    from ilctrack.criterion.norms import _toeplitz_norm_2_estimate

    rng = np.random.default_rng(3)
    for N, p, m in ((50, 2, 2), (80, 1, 1), (40, 3, 2), (30, 1, 3)):
        markov = rng.normal(size=(N, p, m)) * (0.9 ** np.arange(N))[:, None, None]
        T = np.zeros((N * p, N * m))
        for i in range(N):
            for j in range(i + 1):
                T[i * p : (i + 1) * p, j * m : (j + 1) * m] = markov[i - j]
        assert _toeplitz_norm_2_estimate(markov) == pytest.approx(np.linalg.norm(T, 2), rel=1e-9)
