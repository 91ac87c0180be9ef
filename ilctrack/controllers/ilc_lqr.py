"""``ilc_lqr``: ILC as an LQR in the iteration domain (paper section 3.3, eq. 32-36)::

    e_{k+1} = I e_k + (-G_nominal) du_k          (A = I, B = -G_nominal, eq. 33-34)
    u_{k+1} = u_k + du_k,   du_k = -K e_k          (eq. 32)

with K the discrete LQR gain for the error weight Q and the input-change weight R (eq.
35-36), as MATLAB's dlqr returns it. Each weight is a scalar (times I), a per-sample block
repeated over the trial, or a full lifted matrix.

The gain comes in closed form from one SVD (:func:`lqr_gain_svd`), not from a Riccati
solver: with A = I the Riccati equation decouples along the singular vectors of G (after
scaling by the weights' Cholesky factors) into one scalar equation per singular value. It
equals scipy's ``solve_discrete_are`` gain (:func:`lqr_gain`, kept as the reference) to
1e-8 (a test), and takes one (N p)^3 SVD instead of a Riccati solve on (N p)^2 unknowns.

On a nonlinear nominal model (``kind: ode``) G_nominal depends on the input: before each
update the law takes G_k, the lifted LTV operator of the model linearised along the
trajectory it predicts for u_k (:meth:`~ilctrack.core.problem.TrackingProblem.G_at`),
and recomputes K_k = dlqr(I, -G_k, Q, R) from it; Q and R are held fixed. The cost is one
dense (N p)^3 SVD per update (N p = 150: 30 ms at best, up to 0.8 s under a load of 5;
1000: about 1 s), the price of a gain that is the LQR gain of the linearisation the
update is made on rather than of the one along trial 0 (which would be wrong by the same
first-order terms the linearisation changes by).
"""

from __future__ import annotations

from typing import ClassVar, Literal

import numpy as np
from pydantic import Field

from ilctrack.config.schema import LearningConfig, Weight
from ilctrack.controllers.base import IterationOperator, LawDoc, LawSpec, LearningLaw
from ilctrack.core.numerics import (
    INVERSE_NOT_CHECKED,
    check_invertible_lifted,
    check_weight,
    positive_definite,
    weight_matrix,
)
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.protocol import State, Trial, Update
from ilctrack.core.signals import lift, unlift
from ilctrack.core.solve import SolverFailure, SolveStatus

# The gain is a dense (N p)^2 matrix and its SVD keeps about five of them: 4000 rows are
# 128 MB each, 640 MB in all (and a 4000-row SVD takes minutes here; 2000 rows about 15 s
# under load, 1000 about 2 s). Past it the dense gain does not fit.
MAX_LQR = 4_000


class ILCLQRConfig(LearningConfig):
    """ILC with du = -K e_k, K the LQR gain of A = I, B = -G_nominal (paper eq. 32-36)."""

    kind: Literal["ilc_lqr"] = "ilc_lqr"
    nonlinear_nominal: ClassVar[bool] = True  # see ScoredConfig: K of each linearisation
    Q: Weight = Field(
        10.0, description="Error weight: scalar, per sample (p x p) or lifted (Np x Np)."
    )
    R: Weight = Field(0.1, description="Input-change weight: scalar, m x m or lifted (Nm x Nm).")


Config = ILCLQRConfig  # the name every law module gives its config model


def lqr_gain(G: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Discrete LQR gain of e_{k+1} = I e_k + (-G) du_k (eq. 33-36), du = -K e.

    P solves the Riccati equation P = P - P G (R + G^T P G)^{-1} G^T P + Q (scipy), and
    K = (R + B^T P B)^{-1} B^T P A = -(R + G^T P G)^{-1} G^T P, as MATLAB's dlqr returns.
    """
    import scipy.linalg

    I = np.eye(G.shape[0])
    try:
        P = scipy.linalg.solve_discrete_are(I, -G, Q, R)
        K = np.linalg.solve(R + G.T @ P @ G, -G.T @ P)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise SolverFailure("ILC-LQR gain", SolveStatus.ERROR, str(exc).splitlines()[0]) from exc
    if not np.all(np.isfinite(K)):
        raise SolverFailure("ILC-LQR gain", SolveStatus.ERROR, "the gain is not finite")
    return K


def lqr_gain_svd(G: np.ndarray, Q: np.ndarray | float, R: np.ndarray | float) -> np.ndarray:
    """The gain of :func:`lqr_gain` in closed form, for a square G and Q, R positive
    definite (a float means that multiple of I; a semidefinite weight falls back to
    :func:`lqr_gain`).

    With Q = L_q L_q^T, R = L_r L_r^T, the scaled e' = L_q^T e, du' = L_r^T du make the
    weights I and the system e'_{k+1} = e'_k - Gt du', Gt = L_q^T G L_r^{-T} = U S V^T.
    P = U diag(p_i) U^T then solves the Riccati equation, each p_i the positive root of
    s_i^2 p^2 - s_i^2 p - 1 = 0, and the gain of du' = -K' e' is
    K' = -V diag(k_i) U^T with k_i = s_i p_i / (1 + s_i^2 p_i) = 2 / (s_i + sqrt(s_i^2 + 4))
    (the form without cancellation; k_i -> 1 as s_i -> 0). Back in the original
    variables K = L_r^{-T} K' L_q^T. Closed loop: e'_{k+1} = U diag(1 - s_i k_i) U^T e'_k,
    every factor in [0, 1): the stabilising solution.
    """
    import scipy.linalg

    n, scalar = G.shape[0], np.ndim(Q) == 0 and np.ndim(R) == 0
    try:
        if scalar:
            if float(R) <= 0:
                raise np.linalg.LinAlgError("R is not positive definite")
            q, r = float(Q), float(R)
            with np.errstate(all="ignore"):  # an overflow fails the SVD below
                Gt = G * np.sqrt(q / r)
        else:
            Lq = np.linalg.cholesky(_full(Q, n))
            Lr = np.linalg.cholesky(_full(R, G.shape[1]))
            Gt = scipy.linalg.solve_triangular(Lr, (Lq.T @ G).T, lower=True).T
    except np.linalg.LinAlgError:
        # a weight only semidefinite (R = 0, say): no scaling exists; the Riccati solver
        return lqr_gain(G, _full(Q, n), _full(R, G.shape[1]))
    try:
        U, s, Vt = scipy.linalg.svd(Gt, lapack_driver="gesdd", check_finite=False)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise SolverFailure("ILC-LQR gain", SolveStatus.ERROR, str(exc).splitlines()[0]) from exc
    k = 2.0 / (s + np.sqrt(s * s + 4.0))
    K = -(Vt.T * k) @ U.T  # K' = -V diag(k) U^T
    if scalar:
        K *= np.sqrt(q / r)  # L_r^{-T} K' L_q^T with L_q = sqrt(q) I, L_r = sqrt(r) I
    else:
        K = scipy.linalg.solve_triangular(Lr.T, K, lower=False) @ Lq.T
    if not np.all(np.isfinite(K)):
        raise SolverFailure("ILC-LQR gain", SolveStatus.ERROR, "the gain is not finite")
    return K


def _full(W: np.ndarray | float, n: int) -> np.ndarray:
    return float(W) * np.eye(n) if np.ndim(W) == 0 else np.asarray(W, dtype=float)


def _weight(weight, block: int, N: int) -> np.ndarray | float:
    """A config weight lifted over the trial: a scalar stays a scalar (times I)."""
    if isinstance(weight, float | int):
        return float(weight)
    return weight_matrix(weight, block, N)


def dense_G(problem: TrackingProblem, u: np.ndarray | None = None) -> np.ndarray:
    """G_nominal as a dense matrix (check keeps N p within MAX_LQR): for a nonlinear model,
    of its linearisation along the trajectory it predicts for ``u`` (default zeros)."""
    if problem.linearised:
        u = np.zeros((problem.N, problem.nominal.ninputs)) if u is None else u
        G = problem.G_at(u)
        return G.matrix if problem.dense else G.model.lifted()
    return problem.G.matrix if problem.dense else problem.nominal.lifted(problem.N)


def gain(params: Config, problem: TrackingProblem, u: np.ndarray | None = None) -> np.ndarray:
    """K of eq. 35-36 for G_nominal (at ``u``, for a nonlinear model: :func:`dense_G`)."""
    model, N = problem.nominal, problem.N
    Q = _weight(params.Q, model.noutputs, N)
    R = _weight(params.R, model.ninputs, N)
    return lqr_gain_svd(dense_G(problem, u), Q, R)


class LQRLaw(LearningLaw):
    def __init__(
        self,
        problem: TrackingProblem,
        K: np.ndarray,
        *,
        init: str,
        max_iterations: int,
        params: Config | None = None,
    ):
        self.problem = problem
        self.K = K
        self.params = params  # the weights, for a gain per linearisation
        self._gain_at = np.zeros((problem.N, problem.nominal.ninputs)).tobytes()  # K's input
        self.init = init
        self.max_trials = max_iterations + 1

    def update(self, state: State, trial: Trial, measured) -> Update:
        key = np.ascontiguousarray(trial.u, dtype=float).tobytes()
        if self.problem.linearised and key != self._gain_at:
            # K_k of the linearisation along u_k (module docstring)
            self.K = gain(self.params, self.problem, trial.u)
            self._gain_at = key
        # paper eq. 32: du = -K e_k
        du = -self.K @ lift(trial.e)
        return Update(trial.u + unlift(du, self.problem.nominal.ninputs), state)


def check(params: Config, problem: TrackingProblem) -> None:
    model, N = problem.nominal, problem.N
    m, p = model.ninputs, model.noutputs
    check_weight(params.Q, (p, N * p), "controller.Q")
    check_weight(params.R, (m, N * m), "controller.R")
    if not positive_definite(params.Q):
        # eq. 33-36: A = I puts every mode on the unit circle, so the Riccati
        # equation has a stabilising solution only if Q observes all of them.
        raise ValueError(
            "controller.Q: ILC-LQR needs Q positive definite: its Riccati equation "
            "(eq. 33-36, A = I) has no stabilising solution otherwise"
        )
    if problem.linearised:  # the linearisation along the zero input must be invertible
        if m != p:
            raise ValueError(
                f"controller.kind: ilc_lqr needs G_nominal square, ninputs = noutputs, "
                f"got {m} inputs and {p} outputs"
            )
        problem.G.model.markov_check()
    else:
        check_invertible_lifted(model, N, "ilc_lqr", square=True)
    if N * p > MAX_LQR:
        raise ValueError(
            f"duration: ilc_lqr forms a dense gain of size (N noutputs)^2 = {N * p}^2 "
            f"(N = {N}) from an SVD of G_nominal; at most {MAX_LQR} rows here (about "
            f"{5 * 8 * MAX_LQR**2 / 1e6:.0f} MB; the SVD's cost grows with the cube of the "
            "size): shorten duration or lengthen dt"
        )


def build(params: Config, problem: TrackingProblem) -> LQRLaw:
    return LQRLaw(
        problem,
        gain(params, problem),
        init=params.init,
        max_iterations=params.max_iterations,
        params=params,
    )


SPEC = LawSpec(
    kind="ilc_lqr",
    doc=LawDoc(
        label="ILC-LQR",
        summary="LQR gain of the iteration-domain system e_{k+1} = e_k - G_nominal du_k",
        equation="u_{k+1} = u_k - K e_k,  K = dlqr(I, -G_nominal, Q, R)",
        model_required="nominal model (G_nominal)",
        plant_access="one open-loop trial per update",
        validation_note=INVERSE_NOT_CHECKED,
    ),
    config=Config,
    build=build,
    check=check,
    operator=IterationOperator(
        learning_matrix=lambda params, problem: -gain(params, problem),
    ),
)
