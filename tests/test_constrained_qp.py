"""The constrained-ILC QP without cvxpy (ilctrack.core.constrained_qp): DAQP on the dense
problem and PIQP on the states-kept one, each against the cvxpy problem of
ilctrack.controllers.ilc_constrained (the reference), on random plants, weights, limits and
trials that are not in the repo, with every kind of limit active."""

import numpy as np
import pytest
from conftest import make_config

from ilctrack.config.load import ConfigError
from ilctrack.controllers.ilc_constrained import ConstrainedLaw, ILCConstrainedConfig
from ilctrack.core import constrained_qp
from ilctrack.core.models import DiscreteStateSpace
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.solve import SolverFailure, SolveStatus


def random_case(seed: int, n: int, m: int, p: int, N: int, *, rate=True, outputs=True, **weights):
    """A random stable discrete plant, random weights and limits, and a random last trial
    (e, u, y) whose unconstrained step would break every limit."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= 0.95 / max(np.abs(np.linalg.eigvals(A)))
    model = DiscreteStateSpace(A=A, B=rng.normal(size=(n, m)), C=rng.normal(size=(p, n)), dt=0.05)
    limit = float(rng.uniform(0.5, 1.5))
    problem = TrackingProblem(
        nominal=model,
        reference=np.zeros((N, p)),
        x0=np.zeros(n),
        input_limits=(-limit, limit),
        representation="lifted",
    )
    u = rng.uniform(-limit, limit, size=N * m) * 0.5
    G = model.lifted(N)
    y = G @ u
    e = 3 * rng.normal(size=N * p) * np.abs(y).max()  # a large error: big steps wanted
    spread = float(np.abs(y).max())
    config = {
        "Q": rng.uniform(0.5, 2.0, size=p).round(3).tolist(),
        "R": rng.uniform(1e-3, 1e-1, size=m).round(4).tolist(),
        "S": rng.uniform(0.0, 1e-2, size=m).round(4).tolist(),
        "rate_limit": float(rng.uniform(0.05, 0.3)) * limit if rate else None,
        "output_limits": [-0.8 * spread - 0.1, 0.9 * spread + 0.1] if outputs else None,
        **weights,
    }
    return problem, config, (e, u, y)


def law(problem, solver: str, config: dict) -> ConstrainedLaw:
    params = ILCConstrainedConfig(kind="ilc_constrained", init="zeros", solver=solver, **config)
    return ConstrainedLaw(problem, params)


def active(problem, config, u, du) -> dict[str, int]:
    """How many constraints of each kind the solution du meets with equality (to 1e-7)."""
    m = problem.nominal.ninputs
    nxt = u + du
    low, high = problem.input_limits
    counts = {"input": int(np.sum((nxt > high - 1e-7) | (nxt < low + 1e-7)))}
    if config["rate_limit"] is not None:
        rate = np.abs(nxt[m:] - nxt[:-m])
        counts["rate"] = int(np.sum(rate > config["rate_limit"] - 1e-7))
    if config["output_limits"] is not None:
        # y + G du on the nominal model
        y_next = problem.nominal.lifted(problem.N) @ nxt
        lo, hi = config["output_limits"]
        counts["output"] = int(np.sum((y_next > hi - 1e-7) | (y_next < lo + 1e-7)))
    return counts


def kkt_certificate(problem, config, e, u, y, du):
    """Re-derive du from the optimality conditions alone (numpy and NNLS, no QP solver).
    On the constraints du meets with equality (to 1e-7), the equality-constrained QP's KKT
    system [H K_A^T; K_A 0] [du; lam] = [-f; b_A] gives du; and the stationarity
    H du + f = K_lower^T mu_lower - K_upper^T mu_upper with mu >= 0 (NNLS: the multipliers
    need not be unique when limits coincide) certifies that du is the optimum. Returns
    (that du, the relative stationarity residual with nonnegative multipliers). With
    H = G^T Q G + R + S and f = S u - G^T Q e."""
    import scipy.optimize

    N, m = problem.N, problem.nominal.ninputs
    G = problem.nominal.lifted(N)
    q2 = np.tile(config["Q"], N)
    r2, s2 = np.tile(config["R"], N), np.tile(config["S"], N)
    H = G.T @ (q2[:, None] * G) + np.diag(r2 + s2)
    f = s2 * u - G.T @ (q2 * e)
    low, high = problem.input_limits
    rows = [(np.eye(N * m), low - u, high - u)]
    if config["rate_limit"] is not None:
        D = np.eye(N * m, k=m)[:-m] - np.eye(N * m)[:-m]
        rate = D @ u
        rows.append((D, -config["rate_limit"] - rate, config["rate_limit"] - rate))
    if config["output_limits"] is not None:
        lo, hi = config["output_limits"]
        rows.append((G, lo - y, hi - y))
    K = np.vstack([r[0] for r in rows])
    lower, upper = np.concatenate([r[1] for r in rows]), np.concatenate([r[2] for r in rows])
    value = K @ du
    at_upper = value > upper - 1e-7 * (1 + np.abs(upper))
    at_lower = value < lower + 1e-7 * (1 + np.abs(lower))
    A = np.vstack([K[at_upper], K[at_lower]])
    b = np.concatenate([upper[at_upper], lower[at_lower]])
    k = A.shape[0]
    kkt = np.block([[H, A.T], [A, np.zeros((k, k))]])
    derived = np.linalg.lstsq(kkt, np.concatenate([-f, b]), rcond=None)[0][: N * m]
    gradient = H @ du + f
    if k == 0:
        return derived, float(np.abs(gradient).max())
    signed = np.hstack([-K[at_upper].T, K[at_lower].T])
    _, residual = scipy.optimize.nnls(signed, gradient, maxiter=50 * k)
    return derived, float(residual / max(1.0, np.abs(f).max()))


CASES = [  # (seed, nstates, ninputs, noutputs, N)
    (11, 3, 1, 1, 60),
    (12, 4, 2, 2, 40),
    (16, 5, 2, 3, 30),  # more outputs than inputs
    (14, 2, 3, 2, 25),  # more inputs than outputs (H is PD through R)
]


@pytest.mark.parametrize("seed, n, m, p, N", CASES)
def test_daqp_and_piqp_agree_with_the_optimality_conditions_and_the_cvxpy_reference(
    seed, n, m, p, N
):
    problem, config, (e, u, y) = random_case(seed, n, m, p, N)
    y = problem.nominal.lifted(N) @ u  # the trial's output, consistent with the model
    reference = law(problem, "clarabel", config)._solve(e, u, y, 1)
    dense = law(problem, "daqp", config)._solve(e, u, y, 1)
    sparse = law(problem, "sparse", config)._solve(e, u, y, 1)
    counts = active(problem, config, u, dense)
    assert all(c > 0 for c in counts.values()), counts  # every kind of limit binds
    # the two formulations, solved by two unrelated algorithms (an active set on the
    # dense problem, an interior point on the states-kept one), agree
    assert np.abs(dense - sparse).max() < 2e-6  # 1e-6 at most measured
    for du in (dense, sparse):
        derived, stationarity = kkt_certificate(problem, config, e, u, y, du)
        assert np.abs(du - derived).max() < 2e-6
        assert stationarity < 1e-6  # multipliers of the signs of an optimum exist
        nxt = u + du  # and the limits hold
        assert np.all(np.abs(nxt) <= problem.input_limits[1] + 1e-8)
        assert np.abs(nxt[m:] - nxt[:-m]).max() <= config["rate_limit"] + 1e-8
    # cvxpy + Clarabel (1e-10 tolerances) is the least exact of the three: measured
    # 2e-9 ... 7.5e-6 from DAQP, and on seed 11 it oversteps a limit by 5e-11 for a cost
    # 3e-10 lower; its cost agrees to 1e-9 relative everywhere
    assert np.abs(dense - reference).max() < 1e-5

    G = problem.nominal.lifted(N)
    q2, r2, s2 = (np.tile(config[k], N) for k in ("Q", "R", "S"))

    def cost(du):
        return np.sum(q2 * (e - G @ du) ** 2) + np.sum(r2 * du**2) + np.sum(s2 * (u + du) ** 2)

    assert cost(dense) == pytest.approx(cost(reference), rel=1e-9)


@pytest.mark.parametrize("solver", ["daqp", "sparse"])
def test_agrees_with_the_reference_with_only_a_box(solver):
    problem, config, (e, u, y) = random_case(21, 3, 2, 2, 50, rate=False, outputs=False)
    reference = law(problem, "clarabel", config)._solve(e, u, y, 1)
    du = law(problem, solver, config)._solve(e, u, y, 1)
    assert active(problem, config, u, reference)["input"] > 0
    assert np.abs(du - reference).max() < 1e-6


@pytest.mark.parametrize("solver", ["daqp", "sparse"])
def test_without_active_limits_it_is_the_closed_form(solver):
    # limits far away: du = H^{-1} (G^T Q e - S u), H = G^T Q G + R + S, by numpy alone
    problem, config, (e, u, y) = random_case(31, 4, 2, 2, 30, rate=False, outputs=False)
    problem = TrackingProblem(
        nominal=problem.nominal,
        reference=problem.reference,
        x0=problem.x0,
        input_limits=(-1e3, 1e3),  # (at 1e6 PIQP's duality-gap test fails: inaccurate)
        representation="lifted",
    )
    e = e * 1e-3
    G = problem.nominal.lifted(30)
    q2 = np.tile(config["Q"], 30)  # Q = diag of the levels (lifted_weights)
    r, s = np.tile(config["R"], 30), np.tile(config["S"], 30)
    H = G.T @ (q2[:, None] * G) + np.diag(r + s)
    closed = np.linalg.solve(H, G.T @ (q2 * e) - s * u)
    du = law(problem, solver, config)._solve(e, u, y, 1)
    assert np.abs(du - closed).max() < 1e-7 * max(1.0, np.abs(closed).max())


@pytest.mark.parametrize("solver", ["daqp", "sparse", "clarabel"])
def test_an_empty_constraint_set_is_infeasible_on_every_path(solver):
    problem, config, (e, u, y) = random_case(41, 3, 1, 1, 20, rate=False)
    low, high = problem.input_limits
    G = problem.nominal.lifted(20)
    reach = np.abs(G).sum(axis=1).max() * high  # |y + G du| can reach no further
    config["output_limits"] = [reach + 10.0, reach + 11.0]
    with pytest.raises(SolverFailure) as failure:
        law(problem, solver, config)._solve(e, u, np.zeros(20), 1)
    assert failure.value.status is SolveStatus.INFEASIBLE
    assert "ILC-constrained update 1" in str(failure.value)


def test_piqp_and_daqp_statuses_map_onto_the_shared_set():
    import piqp

    names = {s.name for s in piqp.Status.__members__.values()}
    assert names == set(constrained_qp._PIQP_STATUS)
    assert all(isinstance(v, SolveStatus) for v in constrained_qp._PIQP_STATUS.values())


def test_auto_takes_daqp_while_small_and_sparse_above():
    for rows, general in (("box", False), ("general", True)):
        limit = constrained_qp.DENSE_MAX_INPUTS[rows]
        assert constrained_qp.formulation("auto", limit // 2, 2, 2, general) == "daqp"
        assert constrained_qp.formulation("auto", limit // 2 + 1, 2, 2, general) == "sparse"
    assert constrained_qp.formulation("auto", 900, 1, 10, False) == "sparse"  # G: 9000 rows
    assert constrained_qp.formulation("clarabel", 10**6, 2, 2) == "clarabel"


def test_auto_with_a_singular_hessian_falls_back_to_the_sparse_path():
    # two inputs, one output, R = S = 0: G^T Q G is singular, DAQP cannot factor it; the
    # solution is not unique, so compare the cost the reference reaches
    problem, config, (e, u, y) = random_case(51, 3, 2, 1, 20, R=0.0, S=0.0)
    chosen = law(problem, "auto", config)
    assert chosen.solver == "sparse"
    with pytest.raises(SolverFailure):
        law(problem, "daqp", config)
    y = problem.nominal.lifted(20) @ u
    G = problem.nominal.lifted(20)
    q2 = np.tile(config["Q"], 20)

    def cost(du):
        return float(np.sum(q2 * (e - G @ du) ** 2))

    reference = law(problem, "clarabel", config)._solve(e, u, y, 1)
    du = chosen._solve(e, u, y, 1)
    assert cost(du) == pytest.approx(cost(reference), rel=1e-6)


@pytest.mark.parametrize(
    "solver, steps, message",
    [
        ("daqp", 2001, "ilc_constrained with solver daqp builds the lifted G_nominal"),
        ("clarabel", 2001, "ilc_constrained with solver clarabel builds the lifted G_nominal"),
    ],
)
def test_the_dense_solvers_are_refused_above_the_dense_size(solver, steps, message):
    with pytest.raises(ConfigError, match=message):
        make_config(
            "ilc_qp",
            "controller.kind=ilc_constrained",
            "controller.init=zeros",
            f"controller.solver={solver}",
            f"dt={10.0 / steps}",
        )


def test_auto_is_refused_above_the_sparse_size_naming_what_it_chose():
    steps = constrained_qp.MAX_SPARSE_VARIABLES // 6 + 1
    with pytest.raises(ConfigError, match=r"with solver auto \(sparse\) has"):
        make_config(
            "ilc_qp",
            "controller.kind=ilc_constrained",
            "controller.init=zeros",
            "controller.max_iterations=0",
            f"dt={10.0 / steps}",
        )


def test_the_sparse_path_is_refused_above_its_size():
    limit = constrained_qp.MAX_SPARSE_VARIABLES
    steps = limit // 6 + 1  # nstates + ninputs = 6 on the paper's plant
    with pytest.raises(ConfigError, match="ilc_constrained with solver sparse has"):
        make_config(
            "ilc_qp",
            "controller.kind=ilc_constrained",
            "controller.init=zeros",
            "controller.solver=sparse",
            "controller.max_iterations=0",
            f"dt={10.0 / steps}",
        )


def _long_run(N: int, solver: str, iterations: int):
    from conftest import shipped

    from ilctrack.experiment.runner import run_experiment

    cfg = shipped(
        "constrained_rate",
        f"dt={10.0 / N}",
        "collocation=null",
        "controller.init=zeros",
        f"controller.solver={solver}",
        f"controller.max_iterations={iterations}",
    )
    return cfg, run_experiment(cfg)


@pytest.mark.slow
def test_at_N_1000_the_sparse_path_gives_the_dense_paths_run():
    _, dense = _long_run(1000, "daqp", 4)
    _, sparse = _long_run(1000, "sparse", 4)
    assert dense.status == sparse.status == "max_iterations"
    np.testing.assert_allclose(sparse.error_history, dense.error_history, rtol=1e-7)
    assert np.abs(sparse.inputs[-1] - dense.inputs[-1]).max() < 1e-5


@pytest.mark.slow
def test_at_N_10000_every_limit_holds_on_every_trial():
    # configs/constrained_rate.yaml at dt = 1 ms: box 0.9, rate 0.2 per sample, outputs in
    # [-2.05, 1.05] on the nominal prediction; no dense path exists at this size
    cfg, result = _long_run(10_000, "auto", 2)
    assert result.status == "max_iterations" and len(result.error_history) == 3
    assert result.error_history[-1] < 0.5 * result.error_history[0]
    assert np.abs(result.inputs).max() <= 0.9
    for k in (1, 2):
        assert np.abs(np.diff(result.inputs[k], axis=0)).max() <= 0.2 + 1e-7
    from ilctrack.core.operators import SimulatedLifted
    from ilctrack.experiment.build import build_experiment

    G = SimulatedLifted(build_experiment(cfg).problem.nominal, 10_000)
    for k in (0, 1):  # u_{k+1} = u_k + alpha du: the prediction y_k + G du within bounds
        du = (result.inputs[k + 1] - result.inputs[k]).reshape(-1) / cfg.controller.alpha
        predicted = result.outputs[k].reshape(-1) + G.matvec(du)
        assert predicted.min() >= -2.05 - 1e-6 and predicted.max() <= 1.05 + 1e-6


def test_the_daqp_update_is_a_function_of_its_state_and_trial():
    # DAQP starts from the working set in the law's state, never from its memory of the last
    # call: the same (state, trial) gives the same plan bit for bit whatever ran between,
    # and a warm start lands where a cold one does (to rounding)
    from ilctrack.core.protocol import Trial

    problem, config, (e, u, y) = random_case(61, 4, 2, 2, 40)
    y = problem.nominal.lifted(40) @ u
    chosen = law(problem, "daqp", config)
    start = {"updates": 0}

    def trial(scale):
        return Trial(u=u.reshape(40, 2), y=y.reshape(40, 2), e=scale * e.reshape(40, 2))

    first = chosen.update(start, trial(1.0), ())
    assert first.state["working_set"].any()  # limits are active: a working set to keep
    again = chosen.update(first.state, trial(0.9), ()).plan
    chosen.update(start, trial(-0.5), ())  # something else in between
    assert np.array_equal(chosen.update(first.state, trial(0.9), ()).plan, again)
    cold = chosen.update(start, trial(0.9), ()).plan
    assert np.abs(cold - again).max() < 1e-8


def test_the_sparse_paths_output_change_is_G_du():
    # the law's predicted error on the sparse path reads G du off the solver's states
    # (C x_{t+1}); the lifted matrix times du is the other derivation
    problem, config, (e, u, y) = random_case(71, 4, 2, 3, 35)
    G = problem.nominal.lifted(35)
    chosen = law(problem, "sparse", config)
    du = chosen._solve(e, u, G @ u, 1)
    scale = np.abs(G @ du).max()
    assert np.abs(chosen._direct.output_change - G @ du).max() < 1e-8 * scale


@pytest.mark.slow
def test_a_long_trial_on_a_random_plant_agrees_update_after_update():
    # N = 800 samples of a random stable plant (not in the repo), the actual plant 0.85 G,
    # box, rate and output limits all active: five updates, each solved by the sparse
    # interior point and by DAQP's active set on the dense problem from the same trial;
    # neither fails (an inaccurate solve raises), and they agree
    from ilctrack.core.protocol import Trial

    N = 800
    problem, config, _ = random_case(83, 3, 1, 1, N)
    G = problem.nominal.lifted(N)
    low, high = problem.input_limits
    t = np.arange(1, N + 1) / N
    reach = np.abs(G @ np.full(N, high)).max()  # the output a held input reaches
    # a sine and a square wave: the steps make the rate limit bind
    reference = 0.5 * reach * (np.sin(2 * np.pi * t) + 0.4 * np.sign(np.sin(6 * np.pi * t)))
    reference = reference[:, None]
    spread = float(np.abs(reference).max())
    config["output_limits"] = [-0.8 * spread, 0.9 * spread]
    config["rate_limit"] = 0.2 * high
    sparse, dense = law(problem, "sparse", config), law(problem, "daqp", config)
    q2, r2, s2 = (config[k][0] for k in ("Q", "R", "S"))  # one input, one output

    def cost(plan, trial):
        du = plan.reshape(-1) - trial.u.reshape(-1)
        e = trial.e.reshape(-1)
        return q2 * np.sum((e - G @ du) ** 2) + r2 * np.sum(du**2) + s2 * np.sum(plan**2)

    state = {"updates": 0}
    u = np.zeros((N, 1))
    for update in range(5):
        y = (0.85 * G @ u.reshape(-1)).reshape(N, 1)
        trial = Trial(u=u, y=y, e=reference - y)
        step = sparse.update(state, trial, ())
        check = dense.update(state, trial, ())
        # G here has a condition number of 4e17 (R = 0.0035 keeps H definite): DAQP's du
        # meets the optimality conditions to 2e-14, PIQP's stops 3e-10 ... 1.3e-5 from it
        # (Clarabel's 2e-6 on the first update), the cost equal to 2e-10 relative (measured)
        assert np.abs(step.plan - check.plan).max() < 5e-5
        assert cost(step.plan, trial) == pytest.approx(cost(check.plan, trial), rel=1e-9)
        nxt = check.plan.reshape(-1)
        predicted = y.reshape(-1) + G @ (nxt - u.reshape(-1))
        binding = {
            "input": np.sum((nxt > high - 1e-7) | (nxt < low + 1e-7)),
            "rate": np.sum(np.abs(np.diff(nxt)) > config["rate_limit"] - 1e-7),
            "output": np.sum(
                (predicted > config["output_limits"][1] - 1e-7)
                | (predicted < config["output_limits"][0] + 1e-7)
            ),
        }
        if update > 0:  # (the first update, from u = 0, stays inside the box)
            assert all(count > 0 for count in binding.values()), binding
        u, state = step.plan, {"updates": step.state["updates"]}
