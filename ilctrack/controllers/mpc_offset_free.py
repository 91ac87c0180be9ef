"""``mpc_offset_free``: MPC with a disturbance model, an observer and a steady-state target
at every step (Muske and Badgwell 2002; Pannocchia and Rawlings 2003; Maeder, Borrelli
and Morari 2009). Not a learning law: every trial is run the same way.

The nominal model is augmented with ``n_d = noutputs`` constant disturbances ``d``::

    x_{k+1} = A x_k + B u_k + B_d d_k,   d_{k+1} = d_k,   y = C x + C_d d

``disturbance_model: input`` is ``B_d = B``, ``C_d = 0`` (needs as many inputs as
outputs); ``output`` is ``B_d = 0``, ``C_d = I`` (not detectable on a model with an
integrator, such as the paper's double integrator). A steady-state Kalman filter on the
augmented model (:mod:`ilctrack.core.observers`) estimates ``x`` and ``d`` from the measured
outputs. At every step the target of each reference sample ``r`` in the horizon solves

    [I - A, -B; C, 0] [x_s; u_s] = [B_d d^; r - C_d d^]

(the minimum-norm solution when there are more inputs than outputs), and the QP is the
paper's with the prediction through the augmented model and the input cost taken from
the target, ``|u - u_s|_R^2`` (:class:`ilctrack.core.qp.CondensedQP` with an input target).

What it removes: a constant disturbance at the input or the output, and a constant model
error (a gain mismatch), on a constant reference. If the closed loop settles, the
estimator's innovation is zero at the fixed point, so the measured output equals the
estimate ``C x^ + C_d d^``; the target makes that estimate equal to ``r``; the steady error
is zero (the condition: ``[I - A, -B_d; C, C_d]`` of full column rank, checked). What it
cannot remove: error that keeps changing. On a time-varying reference under gain mismatch
the "disturbance" the estimator sees is the mismatch times a changing input, which it
tracks only with the observer's lag, so the circle of the paper still lags (less than
plain MPC's); zero-mean noise and trial-varying disturbances stay in the error. A
disturbance that repeats every trial is learning's job (``mpc_ilc``).

On a nonlinear nominal model (``kind: ode``, :func:`nonlinear_loop`) the disturbance is at
the input, ``x_{k+1} = F(x_k, u_k + d_k)``, estimated by an extended Kalman filter, and the
successive-linearisation MPC of :mod:`ilctrack.core.nonlinear_mpc` predicts with ``d^`` and
takes the input cost from ``u_s = ubar(r) - d^`` (``ubar``: the model's steady inputs of the
reference, computed once).
"""

from __future__ import annotations

from typing import ClassVar, Literal

import numpy as np
from pydantic import Field

from ilctrack.config.schema import Integer, ScoredConfig, Weight
from ilctrack.controllers.base import LawDoc, LawSpec, StaticController
from ilctrack.controllers.mpc import CondensedMPC, KalmanConfig, MPCLoop, kalman, no_linear_gain
from ilctrack.controllers.mpc import check as check_mpc
from ilctrack.core.models import DiscreteStateSpace
from ilctrack.core.numerics import weight_matrix
from ilctrack.core.observers import (
    ExtendedKalmanEstimator,
    KalmanEstimator,
    covariance,
    kalman_gain,
)
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.qp import CondensedQP


class MPCOffsetFreeConfig(ScoredConfig):
    """MPC with a disturbance model, an observer and steady-state targets (no offset)."""

    nonlinear_nominal: ClassVar[bool] = True  # see ScoredConfig: an input disturbance, below
    kind: Literal["mpc_offset_free"] = "mpc_offset_free"
    horizon: Integer = Field(20, ge=1, description="Prediction horizon in steps.")
    iterations: Integer = Field(
        10, ge=1, le=10_000, description="How often the task is repeated (at most 10,000)."
    )
    Q: Weight = Field(10.0, description="Output-error weight (noutputs x noutputs).")
    R: Weight = Field(0.1, description="Weight on u - u_s, the input's distance from its target.")
    disturbance_model: Literal["input", "output"] = Field(
        "input",
        description="Where the modelled constant disturbance enters: input (B_d = B, needs "
        "ninputs = noutputs) or output (C_d = I, not for models with an integrator).",
    )
    observer: KalmanConfig = Field(
        default_factory=KalmanConfig,
        description="The Kalman filter on the augmented model (W of the states, V).",
    )
    disturbance_noise: Weight = Field(
        1e-2,
        description="W_d: covariance of the disturbance's random walk (scalar, or noutputs x "
        "noutputs): larger is a faster, noisier disturbance estimate.",
    )


Config = MPCOffsetFreeConfig  # the name every law module gives its config model


def disturbance_matrices(params: Config, model: DiscreteStateSpace) -> tuple[np.ndarray, ...]:
    """``(B_d, C_d)`` of the configured disturbance model."""
    n, p = model.nstates, model.noutputs
    if params.disturbance_model == "input":
        return model.B, np.zeros((p, model.ninputs))
    return np.zeros((n, p)), np.eye(p)


def augmented(model: DiscreteStateSpace, B_d: np.ndarray, C_d: np.ndarray) -> DiscreteStateSpace:
    """The nominal model with the constant disturbance as extra states."""
    n, nd, m = model.nstates, B_d.shape[1], model.ninputs
    A = np.block([[model.A, B_d], [np.zeros((nd, n)), np.eye(nd)]])
    B = np.vstack([model.B, np.zeros((nd, m))])
    C = np.hstack([model.C, C_d])
    return DiscreteStateSpace(A=A, B=B, C=C, dt=model.dt)


def _full_rank(M: np.ndarray, rank: int) -> bool:
    s = np.linalg.svd(M, compute_uv=False)
    return bool(len(s) >= rank and s[rank - 1] > 1e-9 * max(s[0], 1.0))


def check(params: Config, problem: TrackingProblem) -> None:
    check_mpc(params, problem)
    if problem.linearised:
        nonlinear_loop(params, problem)  # the targets and the filter exist
        return
    model = problem.nominal
    n, m, p = model.nstates, model.ninputs, model.noutputs
    if params.disturbance_model == "input" and m != p:
        raise ValueError(
            f"controller.disturbance_model: an input disturbance model has one disturbance "
            f"per input ({m}) and offset-free tracking needs one per output ({p}): use output"
        )
    target = np.block([[np.eye(n) - model.A, -model.B], [model.C, np.zeros((p, m))]])
    if m < p or not _full_rank(target, n + p):
        raise ValueError(
            "nominal: offset-free tracking needs [I - A, -B; C, 0] of full row rank (at "
            "least as many inputs as outputs and no transmission zero at z = 1): no steady "
            "state reaches every reference, with any disturbance model"
        )
    B_d, C_d = disturbance_matrices(params, model)
    if not _full_rank(np.block([[np.eye(n) - model.A, -B_d], [model.C, C_d]]), n + p):
        # (the input model's matrix is the target's, full rank here: only output fails)
        raise ValueError(
            "controller.disturbance_model: an output disturbance is not observable in steady "
            "state on this nominal model ([I - A, 0; C, I] is rank deficient: it has an "
            "eigenvalue at 1, an integrator): use input"
        )
    observer(params, problem)  # the augmented Kalman filter exists


def observer(params: Config, problem: TrackingProblem) -> KalmanEstimator:
    import scipy.linalg

    model = problem.nominal
    B_d, C_d = disturbance_matrices(params, model)
    aug = augmented(model, B_d, C_d)
    p = model.noutputs
    W = scipy.linalg.block_diag(
        covariance(
            params.observer.process_noise, model.nstates, "controller.observer.process_noise"
        ),
        covariance(params.disturbance_noise, p, "controller.disturbance_noise"),
    )
    L = kalman(params.observer, aug, "controller.observer", W=W)
    z0 = np.concatenate([problem.x0, np.zeros(p)])
    return KalmanEstimator(aug.A, aug.B, aug.C, L, z0)


def target_terms(
    model: DiscreteStateSpace, B_d: np.ndarray, C_d: np.ndarray, horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """``(S_r, S_x)`` with the horizon's target inputs ``U_s = S_r r + S_x z`` for the
    lifted reference window ``r`` ``(H p,)`` and the augmented state ``z = [x; d]``."""
    n, m, p = model.nstates, model.ninputs, model.noutputs
    M = np.block([[np.eye(n) - model.A, -model.B], [model.C, np.zeros((p, m))]])
    P_u = np.linalg.pinv(M)[n:]  # u_s = P_u [B_d d; r - C_d d]
    P_ub, P_ur = P_u[:, :n], P_u[:, n:]
    per_d = P_ub @ B_d - P_ur @ C_d  # u_s = P_ur r + per_d d
    S_r = np.kron(np.eye(horizon), P_ur)
    S_x = np.tile(np.hstack([np.zeros((m, n)), per_d]), (horizon, 1))
    return S_r, S_x


def nonlinear_loop(params: Config, problem: TrackingProblem) -> MPCLoop:
    """Offset-free MPC on a nonlinear nominal model (:mod:`ilctrack.core.nonlinear_mpc`):
    an input disturbance ``x_{k+1} = F(x_k, u_k + d_k)``, estimated with ``x`` by an
    extended Kalman filter (started from the steady-state filter of the augmented model's
    linearisation at x0, its posterior covariance); the successive-linearisation MPC
    predicts with ``d^`` and takes the input cost from ``u_s = ubar(r) - d^``, ``ubar`` the
    model's steady inputs of the reference, computed once (Newton). ValueError naming the
    field: an output disturbance model, a reference with no steady state, a filter that
    does not exist."""
    import scipy.linalg

    from ilctrack.core import nonlinear_mpc

    model = problem.nominal
    n, m, p = model.nstates, model.ninputs, model.noutputs
    if params.disturbance_model != "input":
        raise ValueError(
            "controller.disturbance_model: on a nonlinear nominal model offset-free MPC "
            "models an input disturbance (its steady states are then the model's own, "
            "computed once for the reference): use input"
        )
    if m != p:
        raise ValueError(
            f"controller.disturbance_model: an input disturbance model has one disturbance "
            f"per input ({m}) and offset-free tracking needs one per output ({p})"
        )
    _, steady_inputs = nonlinear_mpc.steady_states(model, problem.reference, problem.x0)
    aug = nonlinear_mpc.InputDisturbanceModel(model)
    W = scipy.linalg.block_diag(
        covariance(params.observer.process_noise, n, "controller.observer.process_noise"),
        covariance(params.disturbance_noise, p, "controller.disturbance_noise"),
    )
    V = covariance(params.observer.measurement_noise, p, "controller.observer.measurement_noise")
    z0 = np.concatenate([problem.x0, np.zeros(m)])
    estimator = ExtendedKalmanEstimator(aug, W, V, np.eye(n + m), z0)
    A0 = np.asarray(ca_jacobian_of_step(aug, z0))
    C0 = np.asarray(ca_jacobian_of_output(aug, z0))
    L, P = kalman_gain(A0, C0, W, V, "controller.observer")
    estimator.P0 = (np.eye(n + m) - L @ C0) @ P  # step 0 has no measurement (mpc.py)
    estimator.reset()
    Q = weight_matrix(params.Q, p)
    R = weight_matrix(params.R, m)
    try:  # with nominal compile: true its compiled step is built here, before any trial
        policy = nonlinear_mpc.SuccessiveLinearisationMPC(
            model,
            reference=problem.reference,
            x0=problem.x0,
            horizon=params.horizon,
            Q=Q,
            R=R,
            input_limits=problem.input_limits,
        )
    except (RuntimeError, OSError) as exc:
        if not getattr(model, "compiled", False):
            raise
        raise ValueError(f"nominal.compile: {exc}") from None  # gcc failed, or the cache
    state_policy = nonlinear_mpc.OffsetFreeMPC(policy, steady_inputs)
    return MPCLoop(state_policy, no_linear_gain, estimator, problem.input_limits)


def ca_jacobian_of_step(model, z: np.ndarray) -> np.ndarray:
    """``dF/dz`` of ``model.F`` at ``(z, u = 0)``."""
    import casadi as ca

    zs, us = ca.SX.sym("z", model.nstates), ca.SX.sym("u", model.ninputs)
    jac = ca.Function("dF", [zs, us], [ca.jacobian(model.F(zs, us), zs)])
    return np.asarray(jac(z, np.zeros(model.ninputs)))


def ca_jacobian_of_output(model, z: np.ndarray) -> np.ndarray:
    """``dH/dz`` of ``model.H`` at ``z``."""
    import casadi as ca

    zs = ca.SX.sym("z", model.nstates)
    return np.asarray(ca.Function("dH", [zs], [ca.jacobian(model.H(zs), zs)])(z))


def mpc_loop(params: Config, problem: TrackingProblem) -> MPCLoop:
    if problem.linearised:
        return nonlinear_loop(params, problem)
    model = problem.nominal
    Q = weight_matrix(params.Q, model.noutputs)
    R = weight_matrix(params.R, model.ninputs)
    B_d, C_d = disturbance_matrices(params, model)
    aug = augmented(model, B_d, C_d)
    target = target_terms(model, B_d, C_d, params.horizon)
    qp = CondensedQP(aug, params.horizon, Q, R, problem.input_limits, input_target=target)
    policy = CondensedMPC(problem, horizon=params.horizon, Q=Q, R=R, qp=qp)
    return MPCLoop(
        policy, lambda: qp.gains(model.ninputs)[1], observer(params, problem), problem.input_limits
    )


def build(params: Config, problem: TrackingProblem) -> StaticController:
    return StaticController(mpc_loop(params, problem).policy(), max_trials=params.iterations)


SPEC = LawSpec(
    kind="mpc_offset_free",
    doc=LawDoc(
        label="Offset-free MPC",
        summary="MPC on the nominal model augmented with a constant disturbance, a Kalman filter "
        "and steady-state targets: no steady offset under constant disturbances or gain mismatch",
        equation="u_k = first input of argmin sum_j |r - C x - C_d d^|_Q^2 + |u - u_s(r, d^)|_R^2",
        model_required="nominal model and a disturbance model, every step",
        plant_access="closed loop: the measured output at every step",
    ),
    config=Config,
    build=build,
    check=check,
    closed_loop=True,
)
