"""``mpc``: receding-horizon model predictive control on the nominal model (paper
sections 2.3 and 3.1, eq. 19-24). Not a learning law: every trial is run the same way.

At each step k, with the measured state x_k, solve on the NOMINAL model::

    min  sum_{j=1..H} (r_{k+j} - C x_{k+j})^T Q (r_{k+j} - C x_{k+j})
       + sum_{j=0..H-1} u_{k+j}^T R u_{k+j}
    s.t. x_{k+j+1} = A x_{k+j} + B u_{k+j},  u_min <= u <= u_max     (eq. 19-22)

and apply the first input to the plant (eq. 23-24).

Two backends solve the same problem. ``condensed`` (the default) eliminates the states
once, ``U^T W U - 2 g^T U`` with a constant Hessian ``W``, and solves each step directly
(:class:`ilctrack.core.qp.CondensedQP`: the unconstrained minimiser when no bound is active,
DAQP's active-set solve, warm, when one is): microseconds a step. ``cvxpy`` (the
reference) models it once with Parameters (DPP) and re-solves it through cvxpy every step
(about 1.6 ms). A test holds both to the same trajectory within 1e-6 with the limits
inactive and binding; on the paper's setup they differ by 1e-13, so its numbers are the
ones cvxpy gave. The default is condensed so that a 1,000-step trial takes milliseconds
and `make reproduce-paper` seconds.

On a nonlinear nominal model (``kind: ode``, :mod:`ilctrack.core.nonlinear_mpc`) the same
cost and bounds are solved with the model's RK4 step in place of ``A``, ``B``, ``C``:
``condensed`` is then successive linearisation (each step the stages linearised along the
previous step's prediction shifted by one, an LTV condensing, one box QP; ``passes``
re-linearisations), ``nlp`` the nonlinear program by multiple shooting and IPOPT (the
reference the default is tested against; on a linear model it solves the linear MPC's
QP, a cross-check). ``cvxpy`` needs a linear model. A linear ``kind: ode`` model is a
``DiscreteStateSpace`` by then and takes the linear path.

Output feedback (``observer:``, every backend): the MPC sees only the measured outputs,
noise included, and acts on the estimate of a steady-state Kalman filter on the nominal
model (:mod:`ilctrack.core.observers`; the noise covariances are the config's
``process_noise`` and ``measurement_noise``); on a nonlinear nominal model, of an extended
Kalman filter (:class:`ilctrack.core.observers.ExtendedKalmanEstimator`). The default, no
observer, is the paper's full-state MPC. It cannot remove an offset a disturbance or a
gain mismatch causes; that is ``mpc_offset_free``.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cached_property
from typing import ClassVar, Literal

import numpy as np
from pydantic import Field

from ilctrack.config.schema import Integer, Schema, ScoredConfig, SolverName, Weight
from ilctrack.controllers.base import LawDoc, LawSpec, StaticController
from ilctrack.core.closed_loop import LinearMPC
from ilctrack.core.numerics import check_weight, weight_matrix
from ilctrack.core.observers import (
    ExtendedKalmanEstimator,
    KalmanEstimator,
    covariance,
    kalman_gain,
    unobservable_step,
)
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.protocol import Policy
from ilctrack.core.qp import CondensedQP
from ilctrack.core.solve import solve


class KalmanConfig(Schema):
    """A steady-state Kalman filter on the model the MPC predicts with (ilctrack.core.observers):
    the MPC then sees only the measured outputs. W and V are tuning knobs: a larger W / V
    trusts the measurements more (a faster, noisier estimate)."""

    process_noise: Weight = Field(
        1e-4, description="W: covariance of the model's state noise (scalar, or nstates x nstates)."
    )
    measurement_noise: Weight = Field(
        1e-4, description="V: covariance of the output noise (scalar, or noutputs x noutputs)."
    )


class MPCConfig(ScoredConfig):
    """Receding-horizon MPC on the nominal model (paper eq. 19-24)."""

    nonlinear_nominal: ClassVar[bool] = True  # see ScoredConfig: nonlinear MPC below
    kind: Literal["mpc"] = "mpc"
    horizon: Integer = Field(20, ge=1, description="Prediction horizon in steps.")
    iterations: Integer = Field(
        10, ge=1, le=10_000, description="How often the task is repeated (at most 10,000)."
    )
    Q: Weight = Field(10.0, description="Output-error weight (noutputs x noutputs), eq. 21.")
    R: Weight = Field(0.1, description="Input weight (ninputs x ninputs), eq. 22.")
    solver: SolverName = Field("clarabel", description="cvxpy solver (backend: cvxpy only).")
    backend: Literal["condensed", "cvxpy", "nlp"] = Field(
        "condensed",
        description="condensed: the condensed QP built once, the unconstrained solution or "
        "DAQP per step (the trajectory of cvxpy's within 1e-6; its speed against cvxpy: "
        "`make bench`, results/bench/bench.md); on a nonlinear nominal model, successive "
        "linearisation along the last prediction and one condensed QP per pass; cvxpy: the "
        "problem through cvxpy and `solver` (the reference, linear models); nlp: the "
        "nonlinear program by multiple shooting and IPOPT (CasADi), warm-started (the "
        "reference on a nonlinear model; on a linear one it solves the same QP).",
    )
    passes: Integer = Field(
        1,
        ge=1,
        le=50,
        description="Successive-linearisation passes per step (nonlinear nominal model, "
        "backend condensed): each re-linearises along the model's trajectory under the last "
        "solution and solves again (Gauss-Newton); more passes approach the nlp backend.",
    )
    jit: bool = Field(
        False,
        description="Compile the linearisation of the horizon to machine code (CasADi's JIT "
        "through the system C compiler, gcc; nonlinear nominal model, backend condensed): "
        "about a second more at start, steps several times faster (`make bench`).",
    )
    observer: KalmanConfig | None = Field(
        None,
        description="Output feedback: a Kalman filter on the nominal model estimates the "
        "state from the measured outputs; default none, the paper's full-state MPC.",
    )

    def describe(self) -> str:
        return "MPC" if self.observer is None else "MPC (output feedback)"

    def measures_state(self) -> bool:
        return self.observer is None


Config = MPCConfig  # the name every law module gives its config model


def psd_sqrt(W: np.ndarray) -> np.ndarray:
    """S with S^T S = W for a symmetric PSD W (so ||S v||^2 = v^T W v)."""
    vals, vecs = np.linalg.eigh((W + W.T) / 2)
    return (vecs * np.sqrt(np.clip(vals, 0.0, None))) @ vecs.T


class MPC:
    """The policy of eq. 19-24 (see the module docstring). Past the end of the trial the
    reference is held at its last sample. The cvxpy problem is built once with Parameters
    (DPP) for the state and the reference window, and re-solved warm."""

    def __init__(
        self,
        problem: TrackingProblem,
        *,
        horizon: int,
        Q: np.ndarray,
        R: np.ndarray,
        solver: str = "clarabel",
    ) -> None:
        import cvxpy as cp

        model, H = problem.nominal, horizon
        self.horizon, self.solver = horizon, solver
        self._window = np.vstack([problem.reference, np.repeat(problem.reference[-1:], H, 0)])
        self._x = cp.Parameter(model.nstates)
        self._ref = cp.Parameter((H, model.noutputs))
        x = cp.Variable((H + 1, model.nstates))
        self._u = cp.Variable((H, model.ninputs))
        Qs, Rs = psd_sqrt(Q), psd_sqrt(R)
        cost = cp.sum_squares((x[1:] @ model.C.T - self._ref) @ Qs) + cp.sum_squares(self._u @ Rs)
        constraints = [x[0] == self._x, x[1:] == x[:-1] @ model.A.T + self._u @ model.B.T]
        if problem.input_limits is not None:
            low, high = problem.input_limits
            constraints += [self._u >= low, self._u <= high]
        self._problem = cp.Problem(cp.Minimize(cost), constraints)
        assert self._problem.is_dcp(dpp=True)

    def reset(self) -> None:
        """Nothing carries over between trials (the warm start is only a starting point)."""

    def __call__(self, k: int, measurement: np.ndarray) -> np.ndarray:
        """The input u_k for the measured state x_k at step k.

        A non-finite state (a plant that blew up) gets a non-finite input, so that the
        trial's error is non-finite and the run is reported as diverged.
        """
        if not np.all(np.isfinite(measurement)):
            return np.full(self._u.shape[1], np.nan)
        self._x.value = measurement
        self._ref.value = self._window[k : k + self.horizon]
        solve(self._problem, self.solver, f"MPC step {k}")
        return np.asarray(self._u.value[0])


def check(params: Config, problem: TrackingProblem) -> None:
    # mpc_offset_free checks with this too: its config has no backend, passes or jit
    backend = getattr(params, "backend", "condensed")
    passes, jit = getattr(params, "passes", 1), getattr(params, "jit", False)
    if problem.linearised and backend == "cvxpy":
        raise ValueError(
            "controller.backend: cvxpy solves the MPC of a linear model, and the nominal "
            "model (kind: ode) is nonlinear: use condensed (successive linearisation) or nlp"
        )
    if passes > 1 and not (problem.linearised and backend == "condensed"):
        raise ValueError(
            "controller.passes: only the successive-linearisation MPC (a nonlinear nominal "
            f"model, backend condensed) re-linearises; with backend {backend} on "
            f"this {'nonlinear' if problem.linearised else 'linear'} model remove it"
        )
    if jit and not (problem.linearised and backend == "condensed"):
        raise ValueError(
            "controller.jit: only the successive-linearisation MPC (a nonlinear nominal "
            "model, backend condensed) is compiled; remove it"
        )
    if jit:
        from ilctrack.core.nonlinear_mpc import jit_compiler

        if jit_compiler() is None:
            raise ValueError(
                "controller.jit: no C compiler (gcc) on this machine for CasADi's JIT; "
                "remove jit (the steps are then evaluated by CasADi's virtual machine)"
            )
    if params.horizon > problem.N:
        raise ValueError(
            f"controller.horizon: {params.horizon} steps exceeds the trial, N = {problem.N}"
        )
    check_weight(params.Q, (problem.nominal.noutputs,), "controller.Q")
    check_weight(params.R, (problem.nominal.ninputs,), "controller.R")
    if params.observer is not None and problem.linearised:
        extended_kalman(params.observer, problem)
    elif params.observer is not None:
        kalman(params.observer, problem.nominal, "controller.observer")
    compiled = getattr(problem.nominal, "compiled", False)
    if compiled and problem.linearised and backend == "condensed" and hasattr(params, "jit"):
        # compile: true builds its libraries before any trial (as the model's own steps in
        # experiment/build.py): the MPC's compiled step, from the disk cache or by gcc now
        nonlinear_policy(params, problem)


def kalman(observer: KalmanConfig, model, field: str, W=None) -> np.ndarray:
    """The Kalman gain L of ``observer`` on ``model`` (its C measured); ``W`` replaces the
    process-noise covariance (offset-free MPC's augmented one)."""
    if W is None:
        W = covariance(observer.process_noise, model.nstates, f"{field}.process_noise")
    V = covariance(observer.measurement_noise, model.noutputs, f"{field}.measurement_noise")
    return kalman_gain(model.A, model.C, W, V, field)[0]


def extended_kalman(observer: KalmanConfig, problem: TrackingProblem) -> ExtendedKalmanEstimator:
    """The extended Kalman filter of ``observer`` on the nonlinear nominal model, started at
    ``x0`` with the posterior covariance of the steady-state filter of the model's
    linearisation at ``(x0, u = 0)`` (step 0 has no measurement).

    ValueError("controller.observer: ...") when that linearisation is not detectable, or
    when the linearisation along the model's trajectory under a zero input (the trajectory
    known before the run) has a window of ``nstates`` samples from which the state cannot
    be recovered (:func:`ilctrack.core.observers.unobservable_step`)."""
    model, field = problem.nominal, "controller.observer"
    W = covariance(observer.process_noise, model.nstates, f"{field}.process_noise")
    V = covariance(observer.measurement_noise, model.noutputs, f"{field}.measurement_noise")
    with np.errstate(all="ignore"):
        ltv = model.linearise(np.zeros((problem.N, model.ninputs)), problem.x0)
    estimator = ExtendedKalmanEstimator(model, W, V, np.eye(model.nstates), problem.x0)
    C_measured = np.stack([np.asarray(estimator._output(x)[1]) for x in ltv.states[:-1]])
    if not (np.isfinite(ltv.A).all() and np.isfinite(C_measured).all()):
        raise ValueError(
            f"{field}: the nominal model's linearisation along its zero-input trajectory from "
            "x0 is not finite: no extended Kalman filter"
        )
    step = unobservable_step(ltv.A, C_measured)
    if step is not None:
        raise ValueError(
            f"{field}: the nominal model's linearisation is unobservable from its outputs "
            f"along its zero-input trajectory from x0 (the {model.nstates} samples from step "
            f"{step} do not determine the state): output feedback cannot estimate it"
        )
    L, P = kalman_gain(ltv.A[0], C_measured[0], W, V, field)
    # step 0 has no measurement (observers module docstring): start from the steady-state
    # filter's posterior covariance, so that the prior of step 1 is its prior P
    estimator.P0 = (np.eye(model.nstates) - L @ C_measured[0]) @ P
    estimator.reset()
    return estimator


class CondensedMPC:
    """The policy of eq. 19-24 as :class:`MPC`, on the condensed QP
    (:class:`ilctrack.core.qp.CondensedQP`): the reference part of every step's QP is computed
    once for the whole trial, so a step is one matrix-vector product and a bounds check
    when no limit is active."""

    def __init__(
        self,
        problem: TrackingProblem,
        *,
        horizon: int,
        Q: np.ndarray,
        R: np.ndarray,
        qp: CondensedQP | None = None,
    ) -> None:
        model, H, N = problem.nominal, horizon, problem.N
        self.horizon = horizon
        # qp: another model's QP with the same inputs and outputs (offset-free MPC's)
        self.qp = CondensedQP(model, H, Q, R, problem.input_limits) if qp is None else qp
        window = np.vstack([problem.reference, np.repeat(problem.reference[-1:], H, 0)])
        p = model.noutputs
        # lifted window of step k: window[k : k + H] flattened, for k = 0 ... N - 1
        index = np.arange(N)[:, None] + np.arange(H)[None, :]
        windows = window[index].reshape(N, H * p)
        self._Ur, self._gr = self.qp.reference_terms(windows)
        self._ninputs = model.ninputs

    def reset(self) -> None:
        """Nothing carries over between trials (DAQP's working set is only a warm start)."""

    def __call__(self, k: int, measurement: np.ndarray) -> np.ndarray:
        # a non-finite state gives non-finite inputs (see MPC.__call__; CondensedQP.solve)
        U = self.qp.solve(measurement, (self._Ur[k], self._gr[k]), f"MPC step {k}")
        return U[: self._ninputs]


class Observed:
    """Output feedback: the state policy acts on the estimate of ``estimator``, which is
    corrected with each measured output and predicts with each input applied."""

    measures = "output"

    def __init__(self, policy: Policy, estimator: KalmanEstimator) -> None:
        self.policy, self.estimator = policy, estimator

    def reset(self) -> None:
        self.policy.reset()
        self.estimator.reset()

    def __call__(self, k: int, measurement: np.ndarray | None) -> np.ndarray:
        x_hat = self.estimator.correct(measurement)
        u = self.policy(k, x_hat)
        self.estimator.predict(x_hat, u)
        return u


class Feedforward:
    """``u_k = policy(k, x) + f_k``, clipped to the input limits (``mpc_ilc``'s learned
    feedforward). The policy acts as if it were alone; the closed loop it makes with the
    feedforward is :func:`ilctrack.core.closed_loop.closed_loop`."""

    def __init__(self, policy: Policy, f: np.ndarray, limits: tuple[float, float] | None):
        self.policy, self.f, self.limits = policy, np.asarray(f, dtype=float), limits

    def reset(self) -> None:
        self.policy.reset()

    def __call__(self, k: int, measurement: np.ndarray) -> np.ndarray:
        u = self.policy(k, measurement) + self.f[k]
        return u if self.limits is None else np.clip(u, *self.limits)


class MPCLoop:
    """An MPC built once (its QP, reference terms and estimator): :meth:`policy` gives the
    policy of a trial, with a feedforward when one is given; ``gain`` is the first-move
    state gain K of the MPC without limits (:meth:`ilctrack.core.qp.CondensedQP.gains`)."""

    def __init__(
        self,
        state_policy: Policy,
        gain: Callable[[], np.ndarray],
        estimator: KalmanEstimator | None,
        limits: tuple[float, float] | None,
    ) -> None:
        self.state_policy, self.estimator, self.limits = state_policy, estimator, limits
        self._gain = gain

    @cached_property
    def linear(self) -> LinearMPC:
        """The MPC as a linear controller (:mod:`ilctrack.core.closed_loop`)."""
        K, e = self._gain(), self.estimator
        if e is None:
            return LinearMPC(K)
        return LinearMPC(K, e.A, e.B, e.C, e.L)

    def policy(self, feedforward: np.ndarray | None = None) -> Policy:
        policy = self.state_policy
        if feedforward is not None:
            policy = Feedforward(policy, feedforward, self.limits)
        if self.estimator is not None:
            policy = Observed(policy, self.estimator)
        return policy


def nonlinear_policy(params: Config, problem: TrackingProblem) -> Policy:
    """The state-feedback MPC on the nominal model through :mod:`ilctrack.core.nonlinear_mpc`:
    successive linearisation (backend condensed, a nonlinear model) or the NLP (backend nlp,
    either model)."""
    from ilctrack.core import nonlinear_mpc  # casadi: imported where it is used

    model = problem.nominal
    common = dict(
        reference=problem.reference,
        x0=problem.x0,
        horizon=params.horizon,
        Q=weight_matrix(params.Q, model.noutputs),
        R=weight_matrix(params.R, model.ninputs),
        input_limits=problem.input_limits,
    )
    if params.backend == "nlp":
        return nonlinear_mpc.NonlinearProgramMPC(model, **common)
    try:
        return nonlinear_mpc.SuccessiveLinearisationMPC(
            model, passes=params.passes, jit=params.jit, **common
        )
    except (RuntimeError, OSError) as exc:
        if not getattr(model, "compiled", False):
            raise
        # the compiled step (nominal compile: true) is built here: gcc failed, or the cache
        raise ValueError(f"nominal.compile: {exc}") from None


def no_linear_gain() -> np.ndarray:
    raise ValueError(
        "controller: the MPC on a nonlinear nominal model (or backend nlp) is not a linear "
        "controller: no first-move gain K"
    )


def mpc_loop(params: Config, problem: TrackingProblem) -> MPCLoop:
    model = problem.nominal
    Q = weight_matrix(params.Q, model.noutputs)
    R = weight_matrix(params.R, model.ninputs)
    if problem.linearised or params.backend == "nlp":
        policy = nonlinear_policy(params, problem)
        estimator = None
        if problem.linearised and params.observer is not None:
            estimator = extended_kalman(params.observer, problem)
        elif params.observer is not None:
            L = kalman(params.observer, model, "controller.observer")
            estimator = KalmanEstimator(model.A, model.B, model.C, L, problem.x0)
        return MPCLoop(policy, no_linear_gain, estimator, problem.input_limits)
    if params.backend == "condensed":
        policy = CondensedMPC(problem, horizon=params.horizon, Q=Q, R=R)
        qp = policy.qp
        gain = lambda: qp.gains(model.ninputs)[1]  # noqa: E731
    else:
        policy = MPC(problem, horizon=params.horizon, Q=Q, R=R, solver=params.solver)
        gain = lambda: CondensedQP(model, params.horizon, Q, R, None).gains(model.ninputs)[1]  # noqa: E731
    estimator = None
    if params.observer is not None:
        L = kalman(params.observer, model, "controller.observer")
        estimator = KalmanEstimator(model.A, model.B, model.C, L, problem.x0)
    return MPCLoop(policy, gain, estimator, problem.input_limits)


def build(params: Config, problem: TrackingProblem) -> StaticController:
    return StaticController(mpc_loop(params, problem).policy(), max_trials=params.iterations)


SPEC = LawSpec(
    kind="mpc",
    doc=LawDoc(
        label="MPC",
        summary="receding-horizon MPC on the nominal model (eq. 19-24): full-state feedback, "
        "or output feedback through a Kalman filter (observer:); on a nonlinear model by "
        "successive linearisation (an extended Kalman filter) or IPOPT (backend: nlp)",
        equation="u_k = first input of argmin sum_j |r - C x|_Q^2 + |u|_R^2 over the horizon",
        model_required="nominal model, every step",
        plant_access="closed loop: the measured state (or, with observer, output) at every step",
    ),
    config=Config,
    build=build,
    check=check,
    closed_loop=True,
)
