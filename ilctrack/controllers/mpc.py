"""Receding-horizon model predictive control (paper sections 2.3 and 3.1, eq. 19-24)."""

from __future__ import annotations

import cvxpy as cp
import numpy as np

from ilctrack.config import MPCController, weight_matrix
from ilctrack.problem import TrackingProblem
from ilctrack.solve import solve


def psd_sqrt(W: np.ndarray) -> np.ndarray:
    """S with S^T S = W for a symmetric PSD W (so ||S v||^2 = v^T W v)."""
    vals, vecs = np.linalg.eigh((W + W.T) / 2)
    return (vecs * np.sqrt(np.clip(vals, 0.0, None))) @ vecs.T


class MPC:
    """At each step k, with the measured state x_k, solve on the NOMINAL model::

        min  sum_{j=1..H} (r_{k+j} - C x_{k+j})^T Q (r_{k+j} - C x_{k+j})
           + sum_{j=0..H-1} u_{k+j}^T R u_{k+j}
        s.t. x_{k+j+1} = A x_{k+j} + B u_{k+j},  u_min <= u <= u_max     (eq. 19-22)

    and apply the first input to the plant (eq. 23-24). Past the end of the trial the
    reference is held at its last sample. The cvxpy problem is built once with
    Parameters (DPP) for the state and the reference window, and re-solved warm.
    """

    def __init__(self, problem: TrackingProblem, params: MPCController) -> None:
        model, H = problem.nominal, params.horizon
        self.params = params
        self._window = np.vstack([problem.reference, np.repeat(problem.reference[-1:], H, 0)])
        self._x = cp.Parameter(model.nstates)
        self._ref = cp.Parameter((H, model.noutputs))
        x = cp.Variable((H + 1, model.nstates))
        self._u = cp.Variable((H, model.ninputs))
        Q = psd_sqrt(weight_matrix(params.Q, model.noutputs))
        R = psd_sqrt(weight_matrix(params.R, model.ninputs))
        cost = cp.sum_squares((x[1:] @ model.C.T - self._ref) @ Q) + cp.sum_squares(self._u @ R)
        constraints = [x[0] == self._x, x[1:] == x[:-1] @ model.A.T + self._u @ model.B.T]
        if problem.input_limits is not None:
            low, high = problem.input_limits
            constraints += [self._u >= low, self._u <= high]
        self._problem = cp.Problem(cp.Minimize(cost), constraints)
        assert self._problem.is_dcp(dpp=True)

    def policy(self, k: int, x: np.ndarray) -> np.ndarray:
        """The input u_k for the measured state x_k at step k.

        A non-finite state (a plant that blew up) gets a non-finite input, so that the
        trial's error is non-finite and the run is reported as diverged.
        """
        if not np.all(np.isfinite(x)):
            return np.full(self._u.shape[1], np.nan)
        self._x.value = x
        self._ref.value = self._window[k : k + self.params.horizon]
        solve(self._problem, self.params.solver, f"MPC step {k}")
        return np.asarray(self._u.value[0])
