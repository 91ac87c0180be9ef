"""Output-feedback MPC (the steady-state Kalman filter of ilctrack.core.observers), offset-free
MPC (mpc_offset_free) and the MPC as a linear closed loop (ilctrack.core.closed_loop), each held
to an independent derivation: the Riccati equation in closed form and as the limit of the
time-varying filter, the separation principle on an exact model, the estimation-error
recursion, zero steady error under constant disturbances and gain mismatch, the step QP
written out in cvxpy, and the lifted closed loop against impulse responses simulated
with the real policies."""

import numpy as np
import pytest
from typer.testing import CliRunner

import ilctrack
from ilctrack.cli.app import app
from ilctrack.controllers import mpc as mpc_module
from ilctrack.controllers import mpc_offset_free
from ilctrack.core.closed_loop import closed_loop
from ilctrack.core.observers import kalman_gain
from ilctrack.experiment.build import build_experiment
from ilctrack.experiment.plant import SimulatedPlant
from ilctrack.paper.configs import NOMINAL
from tests.conftest import discretize, make_config, random_plant

OFFSET_FREE = "controller.kind=mpc_offset_free"
OBSERVER = "controller.observer={process_noise: 0.01, measurement_noise: 0.001}"
DT = 0.1


def loop_of(cfg):
    """The MpcLoop of ``cfg`` (mpc or mpc_offset_free) on its problem, and the experiment."""
    experiment = build_experiment(cfg)
    module = mpc_offset_free if cfg.controller.kind == "mpc_offset_free" else mpc_module
    return module.mpc_loop(cfg.controller, experiment.problem), experiment


# --- 1. the steady-state Kalman gain ------------------------------------------------------


def scalar_riccati(a, c, w, v):
    """The filter DARE of x+ = a x + w, m = c x + v, P = a^2 P - a^2 c^2 P^2 / (c^2 P + v) + w,
    times (c^2 P + v): c^2 P^2 + (v (1 - a^2) - w c^2) P - w v = 0. The roots' product is
    -w v / c^2 <= 0, so the larger root is the one P >= 0 (the stabilising one)."""
    b = v * (1 - a * a) - w * c * c
    P = (-b + np.sqrt(b * b + 4 * c * c * w * v)) / (2 * c * c)
    return P, P * c / (c * c * P + v)


@pytest.mark.parametrize(
    "a,c,w,v",
    [
        (0.5, 1.0, 1.0, 1.0),
        (-0.9, 0.5, 2.0, 0.01),
        (1.0, 1.0, 0.01, 1.0),  # an integrator
        (1.0, 3.0, 1e-4, 1e-4),  # the defaults of the config, on an integrator
        (-1.0, 0.7, 0.3, 2.0),  # on the unit circle, driven by w
        (1.5, 2.0, 0.1, 0.3),  # unstable
        (2.0, 1.0, 0.0, 1.0),  # unstable and no process noise: P = v (a^2 - 1) / c^2 = 3
    ],
)
def test_scalar_kalman_gain_is_the_positive_root_of_the_riccati_quadratic(a, c, w, v):
    """P is the positive root of c^2 P^2 + (v (1 - a^2) - w c^2) P - w v = 0 and
    L = P c / (c^2 P + v); the error of the filter, a (1 - L c), is stable."""
    L, P = kalman_gain(np.array([[a]]), np.array([[c]]), np.array([[w]]), np.array([[v]]))
    P_ref, L_ref = scalar_riccati(a, c, w, v)
    assert L.shape == P.shape == (1, 1)
    np.testing.assert_allclose(P[0, 0], P_ref, rtol=1e-10)
    np.testing.assert_allclose(L[0, 0], L_ref, rtol=1e-10)
    assert abs(a * (1 - L[0, 0] * c)) < 1
    if w == 0.0:
        assert P[0, 0] == pytest.approx(v * (a * a - 1) / c**2, rel=1e-10)


@pytest.mark.parametrize("seed,n,p", [(0, 3, 1), (1, 4, 2), (2, 3, 2), (3, 4, 1)])
def test_kalman_gain_is_the_limit_of_the_time_varying_filter(seed, n, p):
    """From P_0 = I the filter recursion P+ = A (P - P C' (C P C' + V)^-1 C P) A' + W
    converges to the stabilising DARE solution: its limit gives P and L of kalman_gain to
    1e-9, the Riccati residual vanishes and A (I - L C) is stable (here A has a mode
    outside the unit circle)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= 1.1 / np.abs(np.linalg.eigvals(A)).max()  # spectral radius 1.1: unstable
    C = rng.normal(size=(p, n))
    G = rng.normal(size=(n, n))
    W = 0.1 * G @ G.T
    H = rng.normal(size=(p, p))
    V = H @ H.T + 0.05 * np.eye(p)
    P_k = np.eye(n)
    for _ in range(3000):
        S = C @ P_k @ C.T + V
        P_k = A @ (P_k - P_k @ C.T @ np.linalg.solve(S, C @ P_k)) @ A.T + W
        P_k = (P_k + P_k.T) / 2
    L_k = P_k @ C.T @ np.linalg.inv(C @ P_k @ C.T + V)
    L, P = kalman_gain(A, C, W, V)
    np.testing.assert_allclose(P, P_k, rtol=0, atol=1e-9 * np.abs(P_k).max())
    np.testing.assert_allclose(L, L_k, rtol=0, atol=1e-9 * np.abs(L_k).max())
    S = C @ P @ C.T + V
    residual = A @ P @ A.T - A @ P @ C.T @ np.linalg.solve(S, C @ P @ A.T) + W - P
    assert np.abs(residual).max() <= 1e-10 * np.abs(P).max()
    assert np.abs(np.linalg.eigvals(A @ (np.eye(n) - L @ C))).max() < 1


# --- 2.-3. output feedback: separation and convergence of the estimate ------------------


def random_setup(seed, n=3):
    rng = np.random.default_rng(seed)
    return random_plant(rng, n, 2, 2)


@pytest.mark.parametrize("setup", ["paper", "paper-cvxpy", "random"])
def test_output_feedback_on_an_exact_model_from_the_known_x0_is_the_full_state_mpc(setup):
    """On a plant equal to its nominal model, started at the config's x0, without noise,
    the estimate is the state itself (the innovation C x_k - C z_k is zero at every step,
    so the estimation error starts and stays at zero): the output-feedback MPC applies the
    full-state MPC's inputs and gives its outputs, in every trial (the estimator resets)."""
    if setup == "random":
        model = random_setup(5)
        kw = dict(plant=model, nominal=model, x0=[0.3, -0.2, 0.1], collocation=None)
    else:
        kw = dict(plant=NOMINAL, x0=[0.3, -0.2, 0.1, 0.4])
    backend = (
        "controller.backend=cvxpy" if setup == "paper-cvxpy" else "controller.backend=condensed"
    )
    common = ("controller.iterations=2", backend)
    full = ilctrack.run(make_config("mpc", *common, **kw))
    observed = ilctrack.run(make_config("mpc", *common, OBSERVER, **kw))
    assert observed.config.controller.observer is not None
    assert full.error_history[0] > 0.05  # a real trajectory, not a trivial one
    np.testing.assert_allclose(observed.inputs, full.inputs, rtol=0, atol=1e-9)
    np.testing.assert_allclose(observed.outputs, full.outputs, rtol=0, atol=1e-9)
    assert observed.plant_trials == 2


def test_offset_free_on_an_exact_model_from_the_known_x0_estimates_no_disturbance():
    """mpc_offset_free on a plant equal to its nominal model, started at x0, undisturbed:
    the augmented estimate stays [x_k; 0] (zero innovation), so the trial is that of its
    own state policy fed the true state with d = 0, and the disturbance estimate ends at
    zero."""
    model = random_setup(5)
    cfg = make_config(
        "mpc",
        OFFSET_FREE,
        "controller.iterations=1",
        plant=model,
        nominal=model,
        x0=[0.3, -0.2, 0.1],
        collocation=None,
    )
    result = ilctrack.run(cfg)
    loop, experiment = loop_of(cfg)

    class FedTheState:  # measures the true state, passes [x; 0] to the state policy
        def reset(self):
            loop.state_policy.reset()

        def __call__(self, k, x):
            return loop.state_policy(k, np.concatenate([x, np.zeros(2)]))

    plant = SimulatedPlant(experiment.plant_model, experiment.problem.x0)
    u, y = plant.run_closed_loop(FedTheState(), experiment.problem.N)
    assert result.error_history[0] > 0.05
    np.testing.assert_allclose(result.inputs[0], u, rtol=0, atol=1e-9)
    np.testing.assert_allclose(result.outputs[0], y, rtol=0, atol=1e-9)
    policy = loop.policy()
    SimulatedPlant(experiment.plant_model, experiment.problem.x0).run_closed_loop(
        policy, experiment.problem.N
    )
    assert np.abs(policy.estimator.z[3:]).max() < 1e-12


class Recording:
    """The output-feedback policy, recording the estimator's prediction z_k of each x_k."""

    measures = "output"

    def __init__(self, policy):
        self.policy, self.z = policy, []

    def reset(self):
        self.policy.reset()
        self.z = [self.policy.estimator.z.copy()]

    def __call__(self, k, measurement):
        u = self.policy(k, measurement)
        self.z.append(self.policy.estimator.z.copy())
        return u


@pytest.mark.parametrize("seed", [3, 8])
def test_the_estimation_error_obeys_the_filter_error_recursion(seed):
    """With the plant started away from the estimator's x0, the prediction error
    e_k = x_k - z_k obeys e_1 = A e_0 (no measurement at step 0) and e_{k+1} = A (I - L C)
    e_k afterwards (the measurement at step k is C x_k, the output y[k-1]), whatever the
    inputs; it decays to zero."""
    model = random_setup(seed)
    cfg = make_config(
        "mpc", OBSERVER, plant=model, nominal=model, x0=[0.2, 0.1, -0.1], collocation=None
    )
    loop, experiment = loop_of(cfg)
    A, C, L = experiment.problem.nominal.A, experiment.problem.nominal.C, loop.estimator.L
    x_true = np.array([0.9, -0.6, 0.5])
    N = experiment.problem.N
    policy = Recording(loop.policy())
    u, y = SimulatedPlant(experiment.plant_model, x_true).run_closed_loop(policy, N)
    states, y_sim = experiment.plant_model.simulate(u, x_true)
    np.testing.assert_allclose(y, y_sim, atol=1e-12)
    e = states - np.array(policy.z)
    predicted = [x_true - experiment.problem.x0, A @ (x_true - experiment.problem.x0)]
    for _ in range(N - 1):
        predicted.append(A @ (np.eye(3) - L @ C) @ predicted[-1])
    scale = np.abs(e[0]).max()
    np.testing.assert_allclose(e, np.array(predicted), rtol=0, atol=1e-10 * scale)
    assert np.abs(e[-1]).max() < 1e-8 * scale


@pytest.mark.parametrize("seed", [3, 8])
def test_with_an_unknown_initial_state_output_feedback_approaches_full_state_mpc(seed):
    """Every trial starts at x0 plus a fresh offset that the estimator does not know (the
    same offsets for both runs: one seed): the outputs first differ from those of the
    full-state MPC, which measures the true state, and by the end of the trial agree."""
    model = random_setup(seed)
    kw = dict(
        plant=model,
        nominal=model,
        x0=[0.2, 0.1, -0.1],
        collocation=None,
        disturbance={"initial_state": {"sigma": 0.5}},
        seed=4,
    )
    full = ilctrack.run(make_config("mpc", "controller.iterations=2", **kw))
    observed = ilctrack.run(make_config("mpc", "controller.iterations=2", OBSERVER, **kw))
    gap = np.abs(observed.outputs - full.outputs).max(axis=2)  # (trials, N)
    assert np.all(gap[:, :5].max(axis=1) > 1e-2)
    assert np.all(gap[:, -10:].max(axis=1) < 1e-8 * gap[:, :5].max(axis=1))


# --- 4.-5. offset-free MPC ------------------------------------------------------------------

LONG = 500  # samples at dt = 0.1: 50 s, long enough for every closed loop here to settle
TARGET = [0.5, -0.3]


def constant_config(
    kind,
    plant,
    nominal,
    horizon,
    *,
    N=LONG,
    disturbance=None,
    model="input",
    seed=0,
    target=TARGET,
):
    """A trial of N samples of a constant reference, no input limits."""
    overrides = ["controller.iterations=1", f"controller.horizon={horizon}"]
    if kind == "mpc_offset_free":
        overrides += [OFFSET_FREE, f"controller.disturbance_model={model}"]
    return make_config(
        "mpc",
        *overrides,
        plant=plant,
        nominal=nominal,
        x0=None,
        collocation=None,
        input_limits=None,
        reference={"kind": "samples", "values": [target] * N},
        duration=N * DT,
        disturbance=disturbance,
        seed=seed,
    )


def final_error(result, last=10):
    """max |r - y| over the last samples of the first trial."""
    return np.abs(result.reference[-last:] - result.outputs[0, -last:]).max()


def mismatched(seed, nominal):
    """The nominal model with its input gains scaled by 0.6 and 1.4 and A perturbed a
    little (still stable)."""
    rng = np.random.default_rng(100 + seed)
    A, B = np.array(nominal["A"]), np.array(nominal["B"])
    A = A + 0.05 * rng.normal(size=A.shape)
    assert np.linalg.eigvals(A).real.max() < 0
    return {"A": A.tolist(), "B": (B * [0.6, 1.4]).tolist(), "C": nominal["C"]}


IN_DISTURBANCE = {"repeating": {"at": "input", "kind": "constant", "value": [0.2, -0.1]}}
OUT_DISTURBANCE = {"repeating": {"at": "output", "kind": "constant", "value": [0.2, -0.1]}}


@pytest.mark.parametrize("seed,horizon", [(2, 5), (2, 30), (5, 12), (6, 5), (6, 30)])
@pytest.mark.parametrize("case", ["input disturbance", "gain mismatch", "output disturbance"])
def test_offset_free_mpc_has_no_steady_error_where_plain_mpc_has_one(seed, horizon, case):
    """On a stable square plant with a constant reference: a constant input disturbance
    (input disturbance model), a gain mismatch (input model) or a constant output
    disturbance (output model). Once the closed loop settles the innovation is zero, the
    measured output is the estimate C x^ + C_d d^, which the target puts at r: zero steady
    error. Plain MPC (same horizon and weights) keeps an offset."""
    nominal = random_setup(seed, n=3 + seed % 2)
    plant, disturbance, model = {
        "input disturbance": (nominal, IN_DISTURBANCE, "input"),
        "gain mismatch": (mismatched(seed, nominal), None, "input"),
        "output disturbance": (nominal, OUT_DISTURBANCE, "output"),
    }[case]
    cfg = constant_config(
        "mpc_offset_free", plant, nominal, horizon, disturbance=disturbance, model=model
    )
    loop, experiment = loop_of(cfg)
    # the condition of the promise: the closed loop settles well within the trial
    rho = np.abs(np.linalg.eigvals(closed_loop(experiment.plant_model, loop.linear).A)).max()
    assert rho < 0.97
    offset_free = ilctrack.run(cfg)
    plain = ilctrack.run(constant_config("mpc", plant, nominal, horizon, disturbance=disturbance))
    assert final_error(offset_free) < 1e-6
    assert final_error(plain) > 1e-2


@pytest.mark.parametrize("seed", [2, 6])
def test_offset_free_mpc_under_measurement_noise_has_zero_mean_error(seed):
    """With white measurement noise (sigma 0.01) on top of a gain mismatch and a constant
    input disturbance, the mean of the measured error over the last 100 samples is within
    3 sigma / sqrt(100) of zero; plain MPC's mean error is an offset well outside it."""
    nominal = random_setup(seed, n=3 + seed % 2)
    plant = mismatched(seed, nominal)
    sigma = 0.01
    noisy = {**IN_DISTURBANCE, "measurement_noise": {"sigma": sigma}}
    results = [
        ilctrack.run(constant_config(kind, plant, nominal, 12, disturbance=noisy, seed=seed))
        for kind in ("mpc_offset_free", "mpc")
    ]
    offset_free, plain = (np.abs((r.reference - r.outputs[0])[-100:].mean(axis=0)) for r in results)
    assert offset_free.max() < 3 * sigma / np.sqrt(100)
    assert plain.max() > 1e-2
    assert np.std((results[0].reference - results[0].outputs[0])[-100:]) > 0.5 * sigma  # noisy


def test_offset_free_with_more_inputs_than_outputs_settles_on_the_minimum_norm_target():
    """Two inputs, one output, an output disturbance (output model): the target is the
    minimum-norm solution of [I - A, -B; C, 0] [x_s; u_s] = [0; r - d]; on an exact model
    the loop settles with zero error and with the input at that u_s (least squares)."""
    rng = np.random.default_rng(11)
    model = random_plant(rng, 3, 2, 1)
    d, r = 0.15, 0.4
    cfg = constant_config(
        "mpc_offset_free",
        model,
        model,
        12,
        N=800,
        target=[r],
        model="output",
        disturbance={"repeating": {"at": "output", "kind": "constant", "value": d}},
    )
    result = ilctrack.run(cfg)
    assert final_error(result) < 1e-6
    nom = build_experiment(cfg).problem.nominal
    M = np.block([[np.eye(3) - nom.A, -nom.B], [nom.C, np.zeros((1, 2))]])
    target = np.linalg.lstsq(M, np.array([0, 0, 0, r - d]), rcond=None)[0]
    np.testing.assert_allclose(result.inputs[0, -1], target[3:], atol=1e-6)


def test_offset_free_mpc_on_the_paper_plant_tracks_a_constant_reference_without_offset():
    """The paper's double integrator (the plant's velocity gain 0.8 of the nominal's) with
    a constant input disturbance and a constant reference: no steady error with
    mpc_offset_free (input model), an offset with plain MPC (an integrator removes the
    offset of a reference, not that of an input disturbance)."""
    N = 400
    common = dict(
        x0=[0, 0, 0, 0],
        reference={"kind": "samples", "values": [[1.0, -0.5]] * N},
        duration=N * DT,
        input_limits=None,
        disturbance=IN_DISTURBANCE,
    )
    offset_free = ilctrack.run(make_config("mpc", OFFSET_FREE, "controller.iterations=1", **common))
    plain = ilctrack.run(make_config("mpc", "controller.iterations=1", **common))
    assert final_error(offset_free, last=50) < 1e-6
    assert final_error(plain, last=50) > 1e-2


def test_offset_free_mpc_on_the_paper_circle_lags_less_than_mpc_but_still_lags():
    """On the paper's circle under the 0.8 gain mismatch the disturbance the estimator
    sees is the mismatch times a changing input: it tracks it with a lag, so the error is
    smaller than plain MPC's (0.1197, the paper's setup) yet not zero."""
    plain = ilctrack.run(make_config("mpc", "controller.iterations=1"))
    offset_free = ilctrack.run(make_config("mpc", OFFSET_FREE, "controller.iterations=1"))
    assert plain.error_history[0] == pytest.approx(0.1197, abs=1e-4)
    assert 1e-3 < offset_free.error_history[0] < plain.error_history[0]


# --- 6. the offset-free step QP against cvxpy -------------------------------------------


def offset_free_step_in_cvxpy(model, disturbance_model, z, window, Q, R, limits):
    """The step problem written out: states predicted through x+ = A x + B u + B_d d from
    z = [x; d], each window sample r_j's target [x_s; u_s] solved with numpy, cost
    sum_j |r_j - C x_{j+1} - C_d d|_Q^2 + |u_j - u_s(r_j)|_R^2, optional bounds."""
    import cvxpy as cp

    n, m, p = model.nstates, model.ninputs, model.noutputs
    A, B, C = model.A, model.B, model.C
    if disturbance_model == "input":
        B_d, C_d = B, np.zeros((p, m))
    else:
        B_d, C_d = np.zeros((n, p)), np.eye(p)
    x0, d = z[:n], z[n:]
    M = np.block([[np.eye(n) - A, -B], [C, np.zeros((p, m))]])
    u_s = [np.linalg.solve(M, np.concatenate([B_d @ d, r - C_d @ d]))[n:] for r in window]
    H = len(window)
    x, u = cp.Variable((H + 1, n)), cp.Variable((H, m))
    Lq, Lr = np.linalg.cholesky(Q), np.linalg.cholesky(R)
    cost, constraints = 0, [x[0] == x0]
    for j in range(H):
        constraints.append(x[j + 1] == A @ x[j] + B @ u[j] + B_d @ d)
        cost += cp.sum_squares(Lq.T @ (window[j] - C @ x[j + 1] - C_d @ d))
        cost += cp.sum_squares(Lr.T @ (u[j] - u_s[j]))
    if limits is not None:
        constraints += [u >= limits[0], u <= limits[1]]
    problem = cp.Problem(cp.Minimize(cost), constraints)
    problem.solve(solver="CLARABEL", tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)
    assert problem.status == "optimal"
    return u.value.reshape(-1)


@pytest.mark.parametrize(
    "setup,disturbance_model", [("paper", "input"), (3, "input"), (4, "output")]
)
def test_offset_free_step_qp_equals_the_problem_written_out_in_cvxpy(setup, disturbance_model):
    """At an augmented estimate z = [x; d] and a reference window, the input sequence of
    the QP mpc_offset_free builds (its policy's CondensedQP) equals the minimiser of the
    problem written out in cvxpy, to 1e-6: with no limits (the unconstrained solution)
    and with limits that bind (DAQP). The policy's first move at a step near the end (the
    window held at the last sample) is the first input of the same problem."""
    H = 8
    rng = np.random.default_rng(40 + (0 if setup == "paper" else setup))
    F = rng.normal(size=(2, 2))
    Q = (F @ F.T + 2 * np.eye(2)).round(3)
    F = rng.normal(size=(2, 2))
    R = (0.03 * F @ F.T + 0.1 * np.eye(2)).round(3)
    kw = {}
    if setup != "paper":
        model = random_setup(setup)
        kw = dict(plant=model, nominal=model, x0=None, collocation=None)

    def config(limits):
        return make_config(
            "mpc",
            OFFSET_FREE,
            f"controller.horizon={H}",
            f"controller.disturbance_model={disturbance_model}",
            f"controller.Q={Q.tolist()}",
            f"controller.R={R.tolist()}",
            input_limits=limits,
            **kw,
        )

    loop, experiment = loop_of(config(None))
    model = experiment.problem.nominal
    z = rng.normal(size=model.nstates + 2)
    window = rng.normal(size=(H, 2))
    qp = loop.state_policy.qp
    U = qp.solve(z, qp.reference_terms(window.reshape(-1)))
    reference = offset_free_step_in_cvxpy(model, disturbance_model, z, window, Q, R, None)
    np.testing.assert_allclose(U, reference, rtol=0, atol=1e-6 * max(1, np.abs(U).max()))
    # the policy at step k = N - 3: the window is the last 3 samples, then the last held
    N, ref = experiment.problem.N, experiment.problem.reference
    held = np.vstack([ref[N - 3 :], np.repeat(ref[-1:], H - 3, 0)])
    first = offset_free_step_in_cvxpy(model, disturbance_model, z, held, Q, R, None)[:2]
    np.testing.assert_allclose(loop.state_policy(N - 3, z), first, atol=1e-6)

    bound = 0.4 * np.abs(U).max()
    loop, _ = loop_of(config([-bound, bound]))
    qp = loop.state_policy.qp
    U = qp.solve(z, qp.reference_terms(window.reshape(-1)))
    reference = offset_free_step_in_cvxpy(
        model, disturbance_model, z, window, Q, R, (-bound, bound)
    )
    assert qp.active_set_solves == 1  # the bounds bind: DAQP solved it
    assert np.sum(np.isclose(np.abs(reference), bound, atol=1e-7)) >= 2
    np.testing.assert_allclose(U, reference, rtol=0, atol=1e-6 * max(1, bound))


# --- 7. refusals ------------------------------------------------------------------------------

runner = CliRunner()


def paper_dict(**controller):
    from ilctrack.paper.configs import paper_config

    data = paper_config("mpc")
    data["controller"].update(controller)
    return data


def two_inputs_one_output(**controller):
    data = paper_dict(**controller)
    del data["signals"]
    model = {"A": [[-1.0, 0.5], [0.0, -2.0]], "B": [[1.0, 0.0], [0.0, 1.0]], "C": [[1.0, 1.0]]}
    data.update(plant=model, nominal=model, x0=None, collocation=None)
    data["reference"] = {"kind": "samples", "values": [[0.5]] * 100}
    return data


def unseen_integrator(**controller):
    """A state with dx/dt = 0 (eigenvalue 1 in discrete time) that the output never sees."""
    data = paper_dict(**controller)
    del data["signals"]
    model = {"A": [[-1.0, 0.0], [0.0, 0.0]], "B": [[1.0], [1.0]], "C": [[1.0, 0.0]]}
    data.update(plant=model, nominal=model, x0=None, collocation=None)
    data["reference"] = {"kind": "samples", "values": [[0.5]] * 100}
    return data


def zero_at_one(**controller):
    """s / ((s + 1) (s + 2)): no DC gain, a transmission zero at z = 1 once sampled."""
    data = paper_dict(**controller)
    del data["signals"]
    model = {"A": [[0.0, 1.0], [-2.0, -3.0]], "B": [[0.0], [1.0]], "C": [[0.0, 1.0]]}
    data.update(plant=model, nominal=model, x0=None, collocation=None)
    data["reference"] = {"kind": "samples", "values": [[0.5]] * 100}
    return data


REFUSED = {
    "output model on the double integrator": (
        paper_dict(kind="mpc_offset_free", disturbance_model="output"),
        "controller.disturbance_model: an output disturbance is not observable",
        paper_dict(kind="mpc_offset_free", disturbance_model="input"),
    ),
    "input model with 2 inputs and 1 output": (
        two_inputs_one_output(kind="mpc_offset_free", disturbance_model="input"),
        "controller.disturbance_model: an input disturbance model has one disturbance per input",
        two_inputs_one_output(kind="mpc_offset_free", disturbance_model="output"),
    ),
    "input model on a zero at z = 1": (
        zero_at_one(kind="mpc_offset_free", disturbance_model="input"),
        "nominal: offset-free tracking needs [I - A, -B; C, 0] of full row rank",
        zero_at_one(),
    ),
    "output model on a zero at z = 1": (
        zero_at_one(kind="mpc_offset_free", disturbance_model="output"),
        "nominal: offset-free tracking needs [I - A, -B; C, 0] of full row rank",
        zero_at_one(),
    ),
    "observer on an undetectable model": (
        unseen_integrator(observer={"process_noise": 0.01}),
        "controller.observer: the steady-state Kalman filter does not exist",
        unseen_integrator(),
    ),
    "process_noise of the wrong size": (
        paper_dict(observer={"process_noise": np.eye(3).tolist()}),
        "controller.observer.process_noise: must be a scalar or 4x4, got 3x3",
        paper_dict(observer={"process_noise": np.eye(4).tolist()}),
    ),
    "offset-free process_noise of the wrong size": (
        paper_dict(kind="mpc_offset_free", observer={"process_noise": np.eye(6).tolist()}),
        "controller.observer.process_noise: must be a scalar or 4x4, got 6x6",
        paper_dict(kind="mpc_offset_free", observer={"process_noise": np.eye(4).tolist()}),
    ),
}


@pytest.mark.parametrize("case", list(REFUSED))
def test_impossible_observers_and_disturbance_models_are_refused_in_one_line(write_config, case):
    """`ilctrack validate` exits 2 with one line naming the file and the field; the same
    config with that one thing changed is valid (the refusal is about it)."""
    bad, expected, good = REFUSED[case]
    path = write_config(bad, "bad.yaml")
    result = runner.invoke(app, ["validate", str(path)])
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit) and "Traceback" not in result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1, result.output
    assert lines[0].startswith(f"error: {path}: ") and expected in lines[0], lines[0]
    fine = runner.invoke(app, ["validate", str(write_config(good, "good.yaml"))])
    assert fine.exit_code == 0, fine.output


def test_the_remedy_a_disturbance_model_refusal_names_is_accepted(write_config):
    """A refusal that says "use output" (or "use input") names a disturbance model that
    validates on the same config; where no disturbance model can work (a transmission
    zero at z = 1: no steady state reaches every reference) it names none."""
    bad = paper_dict(kind="mpc_offset_free", disturbance_model="output")
    result = runner.invoke(app, ["validate", str(write_config(bad, "bad.yaml"))])
    assert result.exit_code == 2
    remedy = result.output.strip().rsplit("use ", 1)[1]
    assert remedy in ("input", "output"), result.output
    bad["controller"]["disturbance_model"] = remedy
    fixed = runner.invoke(app, ["validate", str(write_config(bad, "fixed.yaml"))])
    assert fixed.exit_code == 0, fixed.output
    for model in ("input", "output"):
        hopeless = zero_at_one(kind="mpc_offset_free", disturbance_model=model)
        result = runner.invoke(app, ["validate", str(write_config(hopeless, "bad.yaml"))])
        assert result.exit_code == 2 and "with any disturbance model" in result.output
        assert "use " not in result.output, result.output


# --- 8. the closed loop as a linear system ----------------------------------------------


SHORT = 32  # samples (12 for the cvxpy backend, 1.6 ms a step)


def bigger_plant(nominal):
    """The nominal model with a fourth, fast state that both inputs drive and both
    outputs see: a plant with more states than the model (x0 left out)."""
    A, B, C = (np.array(nominal[k]) for k in "ABC")
    return {
        "A": np.block([[A, np.zeros((3, 1))], [np.zeros((1, 3)), -8.0]]).tolist(),
        "B": np.vstack([B, [[1.0, -0.5]]]).tolist(),
        "C": np.hstack([C, [[0.3], [-0.2]]]).tolist(),
    }


def closed_loop_config(setup, law):
    """Full-state MPC, output-feedback MPC (condensed or cvxpy) or mpc_offset_free,
    without input limits, on the paper's setup, on a random nominal model with a
    mismatched plant, or with a plant of more states than the nominal model."""
    kw = {}
    if setup != "paper":
        nominal = random_setup(7)
        plant = mismatched(7, nominal) if setup == "random" else bigger_plant(nominal)
        x0 = [0.2, -0.1, 0.3] if setup == "random" else None
        kw = dict(plant=plant, nominal=nominal, x0=x0, collocation=None)
    N = 12 if law == "output feedback, cvxpy" else SHORT
    overrides = {
        "state feedback": (),
        "output feedback": (OBSERVER,),
        "output feedback, cvxpy": (OBSERVER, "controller.backend=cvxpy"),
        "offset-free": (OFFSET_FREE,),
    }[law]
    cfg = make_config(
        "mpc",
        "controller.horizon=10",
        "controller.iterations=1",
        *overrides,
        input_limits=None,
        duration=N * DT,
        **kw,
    )
    return cfg, N


def simulated_lifted(loop, model, x0, N):
    """Columns j m + i: y with a unit feedforward at sample j on input i minus y without,
    both from closed-loop trials of the real policy."""
    plant = SimulatedPlant(model, x0)
    m, p = model.ninputs, model.noutputs
    _, y0 = plant.run_closed_loop(loop.policy(), N)
    lifted = np.empty((N * p, N * m))
    for j in range(N):
        for i in range(m):
            f = np.zeros((N, m))
            f[j, i] = 1.0
            _, y = plant.run_closed_loop(loop.policy(f), N)
            lifted[:, j * m + i] = (y - y0).reshape(-1)
    return lifted, y0


CLOSED_LOOPS = [
    (setup, law)
    for setup in ("paper", "random", "bigger plant")
    for law in ("state feedback", "output feedback", "offset-free")
] + [("paper", "output feedback, cvxpy")]  # cvxpy once: 1.6 ms a step


@pytest.mark.parametrize("setup,law", CLOSED_LOOPS)
def test_closed_loop_lifted_matrix_equals_simulated_impulse_responses(setup, law):
    """The lifted matrix of closed_loop(model, loop.linear) is the map from an additive
    feedforward f to y under the real policy (limits off): its columns are the simulated
    differences y(unit impulse on input i at sample j) - y(f = 0), to 1e-8 relative, on
    the nominal model and on the actual plant (mismatched, or with more states: then
    state feedback has no closed loop, and says so)."""
    if setup == "bigger plant" and law == "state feedback":
        # refused when the config is validated; closed_loop refuses it too
        with pytest.raises(ValueError, match="measures the plant's full state"):
            closed_loop_config(setup, law)
        cfg, N = closed_loop_config("random", law)
        loop, experiment = loop_of(cfg)
        bigger = bigger_plant(random_setup(7))
        plant = discretize(type("M", (), {k: bigger[k] for k in "ABC"}), DT)
        with pytest.raises(
            ValueError,
            match="plant: state-feedback MPC measures 3 states, the "
            "plant has 4; give the MPC an observer",
        ):
            closed_loop(plant, loop.linear)
        return
    cfg, N = closed_loop_config(setup, law)
    loop, experiment = loop_of(cfg)
    models = [(experiment.problem.nominal, experiment.problem.x0)]
    models.append((experiment.plant_model, experiment.plant_x0))
    for model, x0 in models:
        G = closed_loop(model, loop.linear).lifted(N)
        simulated, y0 = simulated_lifted(loop, model, x0, N)
        assert np.abs(y0).max() > 0.5  # the trial without feedforward moves: r is not zero
        np.testing.assert_allclose(G, simulated, rtol=0, atol=1e-8 * np.abs(G).max())
    if setup == "random" and law != "state feedback":  # the estimator is in the loop
        state, _ = loop_of(closed_loop_config(setup, "state feedback")[0])
        G_state = closed_loop(experiment.plant_model, state.linear).lifted(N)
        G = closed_loop(experiment.plant_model, loop.linear).lifted(N)
        assert np.abs(G - G_state).max() > 1e-4 * np.abs(G).max()


def test_full_state_mpc_on_a_plant_of_other_state_count_is_refused_in_one_line(write_config):
    """The MPC without observer measures the plant's state with its nominal model's size:
    validate refuses a plant of another state count in one line (exit 2), as it accepts
    the same config with an observer."""
    from ilctrack.paper.configs import paper_config

    data = paper_config("mpc")
    del data["signals"]
    nominal = random_setup(7)
    data.update(plant=bigger_plant(nominal), nominal=nominal, x0=None, collocation=None)
    data["controller"]["observer"] = {}
    good = runner.invoke(app, ["validate", str(write_config(data, "good.yaml"))])
    assert good.exit_code == 0, good.output
    del data["controller"]["observer"]
    path = write_config(data, "bad.yaml")
    result = runner.invoke(app, ["validate", str(path)])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {path}: "), result.output


# --- 9. determinism under noise -------------------------------------------------------------


@pytest.mark.parametrize("law", [OBSERVER, OFFSET_FREE])
def test_the_same_seed_gives_the_same_noisy_trials_and_another_seed_others(law):
    """Measurement noise and initial-state variation drawn from the config's seed: the
    same seed reproduces every number of output-feedback MPC and mpc_offset_free, another
    seed gives other numbers, and each trial draws fresh noise."""
    disturbance = {"measurement_noise": {"sigma": 0.01}, "initial_state": {"sigma": 0.05}}

    def run(seed):
        cfg = make_config("mpc", law, "controller.iterations=2", disturbance=disturbance, seed=seed)
        return ilctrack.run(cfg)

    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a.outputs, b.outputs)
    np.testing.assert_array_equal(a.inputs, b.inputs)
    assert a.error_history == b.error_history
    assert a.noise_free_error_history is not None
    assert a.noise_free_error_history == b.noise_free_error_history
    assert np.abs(a.outputs - c.outputs).max() > 1e-3
    assert np.abs(a.inputs - c.inputs).max() > 1e-3
    assert np.abs(a.outputs[0] - a.outputs[1]).max() > 1e-3
