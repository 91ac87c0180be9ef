"""Model-based ILC learning laws (paper section 3.3, eq. 26-36).

A law is built once from the problem (``__init__`` precomputes what it needs) and then
maps the last trial's input and error to the next input with :meth:`update`. Shapes
follow :mod:`ilctrack.signals`: ``u`` is ``(N, ninputs)``, ``e`` is ``(N, noutputs)``.
"""

from __future__ import annotations

from typing import Protocol

import cvxpy as cp
import numpy as np
import scipy.linalg

from ilctrack.config import ILCLQRController, ILCQPController, weight_matrix
from ilctrack.problem import TrackingProblem
from ilctrack.signals import lift, unlift
from ilctrack.solve import SolverFailure, SolveStatus, solve


class LearningLaw(Protocol):
    def update(self, u: np.ndarray, e: np.ndarray) -> np.ndarray:
        """The next trial's input from this trial's input and error."""
        ...


class QPLaw:
    """ILC-QP, eq. 28-31 with the constraint of eq. 45::

        u_{k+1} = u_k + du,   du = argmin du^T du  s.t.  G_nominal du = e_k.

    The paper prints b_eq = zeros (eq. 31), which gives du = 0; eq. 45 says the right-hand
    side is e_k. With G_nominal square and invertible, du = G_nominal^{-1} e_k. The QP is
    built once with e_k as a cvxpy Parameter and re-solved every trial. ``residuals``
    keeps max |G du - e_k| / max |e_k| of every update: how exactly each solve met eq. 45.
    """

    def __init__(self, problem: TrackingProblem, params: ILCQPController) -> None:
        G = problem.nominal_lifted
        self._G = G
        self.residuals: list[float] = []
        self._solver = params.solver
        self._ninputs = problem.nominal.ninputs
        self._error = cp.Parameter(G.shape[0])
        self._du = cp.Variable(G.shape[1])
        self._problem = cp.Problem(
            cp.Minimize(cp.sum_squares(self._du)), [G @ self._du == self._error]
        )
        self._trial = 0

    def update(self, u: np.ndarray, e: np.ndarray) -> np.ndarray:
        self._error.value = lift(e)
        self._trial += 1
        solve(self._problem, self._solver, f"ILC-QP update {self._trial}", precise=True)
        du = self._du.value
        scale = max(float(np.abs(self._error.value).max()), np.finfo(float).tiny)
        self.residuals.append(float(np.abs(self._G @ du - self._error.value).max()) / scale)
        return u + unlift(du, self._ninputs)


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


class LQRLaw:
    """ILC-LQR, eq. 32-36: ``u_{k+1} = u_k - K e_k`` with K from :func:`lqr_gain`.

    Q weighs the error and R the input change; each is a scalar (times I), a per-sample
    block repeated over the trial, or a full lifted matrix.
    """

    def __init__(self, problem: TrackingProblem, params: ILCLQRController) -> None:
        model, N = problem.nominal, problem.N
        Q = weight_matrix(params.Q, model.noutputs, N)
        R = weight_matrix(params.R, model.ninputs, N)
        self.K = lqr_gain(problem.nominal_lifted, Q, R)
        self._ninputs = model.ninputs

    def update(self, u: np.ndarray, e: np.ndarray) -> np.ndarray:
        # paper eq. 32: du = -K e_k
        return u + unlift(-self.K @ lift(e), self._ninputs)
