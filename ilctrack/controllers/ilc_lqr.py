"""``ilc_lqr``: ILC as an LQR in the iteration domain (paper section 3.3, eq. 32-36)::

    e_{k+1} = I e_k + (-G_nominal) du_k          (A = I, B = -G_nominal, eq. 33-34)
    u_{k+1} = u_k + du_k,   du_k = -K e_k          (eq. 32)

with K the discrete LQR gain for the error weight Q and the input-change weight R (eq.
35-36), as MATLAB's dlqr returns it. Each weight is a scalar (times I), a per-sample block
repeated over the trial, or a full lifted matrix.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import scipy.linalg
from pydantic import Field

from ilctrack.controllers.base import LawSpec, LearningLaw, State, Trial, Update
from ilctrack.numerics import (
    INVERSE_NOT_CHECKED,
    check_invertible_lifted,
    check_weight,
    positive_definite,
    weight_matrix,
)
from ilctrack.problem import TrackingProblem
from ilctrack.schema import LearningConfig, Weight
from ilctrack.signals import lift, unlift
from ilctrack.solve import SolverFailure, SolveStatus

# The Riccati solve is O((N p)^3) in time and keeps several (N p)^2 matrices: 800 rows
# take about 20 s and 50 MB here; 4000 would take hours.
MAX_LQR = 800


class ILCLQRConfig(LearningConfig):
    """ILC with du = -K e_k, K the LQR gain of A = I, B = -G_nominal (paper eq. 32-36)."""

    kind: Literal["ilc_lqr"] = "ilc_lqr"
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
    I = np.eye(G.shape[0])
    try:
        P = scipy.linalg.solve_discrete_are(I, -G, Q, R)
        K = np.linalg.solve(R + G.T @ P @ G, -G.T @ P)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise SolverFailure("ILC-LQR gain", SolveStatus.ERROR, str(exc).splitlines()[0]) from exc
    if not np.all(np.isfinite(K)):
        raise SolverFailure("ILC-LQR gain", SolveStatus.ERROR, "the gain is not finite")
    return K


def gain(params: Config, problem: TrackingProblem) -> np.ndarray:
    model, N = problem.nominal, problem.N
    Q = weight_matrix(params.Q, model.noutputs, N)
    R = weight_matrix(params.R, model.ninputs, N)
    return lqr_gain(problem.G.matrix, Q, R)


class LQRLaw(LearningLaw):
    def __init__(self, problem: TrackingProblem, K: np.ndarray, *, init: str, max_iterations: int):
        self.problem = problem
        self.K = K
        self.init = init
        self.max_trials = max_iterations + 1

    def update(self, state: State, trial: Trial, measured) -> Update:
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
    check_invertible_lifted(model, N, "ilc_lqr", square=True)
    if N * p > MAX_LQR:
        raise ValueError(
            f"duration: ilc_lqr solves a Riccati equation of size N noutputs = {N * p} "
            f"(N = {N}); at most {MAX_LQR} here (its cost grows with the cube of the size): "
            "shorten duration or lengthen dt"
        )


def build(params: Config, problem: TrackingProblem) -> LQRLaw:
    return LQRLaw(
        problem, gain(params, problem), init=params.init, max_iterations=params.max_iterations
    )


SPEC = LawSpec(
    kind="ilc_lqr",
    label="ILC-LQR",
    summary="LQR gain of the iteration-domain system e_{k+1} = e_k - G_nominal du_k",
    equation="u_{k+1} = u_k - K e_k,  K = dlqr(I, -G_nominal, Q, R)",
    model_required="nominal model (G_nominal)",
    plant_access="one open-loop trial per update",
    config=Config,
    build=build,
    check=check,
    validation_note=INVERSE_NOT_CHECKED,
    learning_matrix=lambda params, problem: -gain(params, problem),
)
