"""``mpc``: receding-horizon model predictive control on the nominal model (paper
sections 2.3 and 3.1, eq. 19-24). Not a learning law: every trial is run the same way.

At each step k, with the measured state x_k, solve on the NOMINAL model::

    min  sum_{j=1..H} (r_{k+j} - C x_{k+j})^T Q (r_{k+j} - C x_{k+j})
       + sum_{j=0..H-1} u_{k+j}^T R u_{k+j}
    s.t. x_{k+j+1} = A x_{k+j} + B u_{k+j},  u_min <= u <= u_max     (eq. 19-22)

and apply the first input to the plant (eq. 23-24).

Two backends solve the same problem. ``condensed`` (the default) eliminates the states
once, ``U^T W U - 2 g^T U`` with a constant Hessian ``W``, and solves each step directly
(:class:`ilctrack.qp.CondensedQP`: the unconstrained minimiser when no bound is active,
DAQP's active-set solve, warm, when one is): microseconds a step. ``cvxpy`` (the
reference) models it once with Parameters (DPP) and re-solves it through cvxpy every step
(about 1.6 ms). A test holds both to the same trajectory within 1e-6 with the limits
inactive and binding; on the paper's setup they differ by 1e-13, so its numbers are the
ones cvxpy gave. The default is condensed so that a 1,000-step trial takes milliseconds
and `make reproduce-paper` seconds.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from ilctrack.controllers.base import LawSpec, StaticController
from ilctrack.numerics import check_weight, weight_matrix
from ilctrack.problem import TrackingProblem
from ilctrack.qp import CondensedQP
from ilctrack.schema import Integer, ScoredConfig, SolverName, Weight
from ilctrack.solve import solve


class MPCConfig(ScoredConfig):
    """Receding-horizon MPC on the nominal model (paper eq. 19-24)."""

    kind: Literal["mpc"] = "mpc"
    horizon: Integer = Field(20, ge=1, description="Prediction horizon in steps.")
    iterations: Integer = Field(10, ge=1, description="How often the task is repeated.")
    Q: Weight = Field(10.0, description="Output-error weight (noutputs x noutputs), eq. 21.")
    R: Weight = Field(0.1, description="Input weight (ninputs x ninputs), eq. 22.")
    solver: SolverName = Field("clarabel", description="cvxpy solver (backend: cvxpy only).")
    backend: Literal["condensed", "cvxpy"] = Field(
        "condensed",
        description="condensed: the condensed QP built once, the unconstrained solution or "
        "DAQP per step (the trajectory of cvxpy's within 1e-6, about 100x faster); cvxpy: "
        "the problem through cvxpy and `solver` (the reference).",
    )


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
    if params.horizon > problem.N:
        raise ValueError(
            f"controller.horizon: {params.horizon} steps exceeds the trial, N = {problem.N}"
        )
    check_weight(params.Q, (problem.nominal.noutputs,), "controller.Q")
    check_weight(params.R, (problem.nominal.ninputs,), "controller.R")


class CondensedMPC:
    """The policy of eq. 19-24 as :class:`MPC`, on the condensed QP
    (:class:`ilctrack.qp.CondensedQP`): the reference part of every step's QP is computed
    once for the whole trial, so a step is one matrix-vector product and a bounds check
    when no limit is active."""

    def __init__(
        self, problem: TrackingProblem, *, horizon: int, Q: np.ndarray, R: np.ndarray
    ) -> None:
        model, H, N = problem.nominal, horizon, problem.N
        self.horizon = horizon
        self.qp = CondensedQP(model, H, Q, R, problem.input_limits)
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


def build(params: Config, problem: TrackingProblem) -> StaticController:
    model = problem.nominal
    if params.backend == "condensed":
        fast = CondensedMPC(
            problem,
            horizon=params.horizon,
            Q=weight_matrix(params.Q, model.noutputs),
            R=weight_matrix(params.R, model.ninputs),
        )
        return StaticController(fast, max_trials=params.iterations)
    policy = MPC(
        problem,
        horizon=params.horizon,
        Q=weight_matrix(params.Q, model.noutputs),
        R=weight_matrix(params.R, model.ninputs),
        solver=params.solver,
    )
    return StaticController(policy, max_trials=params.iterations)


SPEC = LawSpec(
    kind="mpc",
    label="MPC",
    summary="receding-horizon MPC on the nominal model, full-state feedback (eq. 19-24)",
    equation="u_k = first input of argmin sum_j |r - C x|_Q^2 + |u|_R^2 over the horizon",
    model_required="nominal model, every step",
    plant_access="closed loop: the measured state at every step",
    config=Config,
    build=build,
    check=check,
    learning=False,
)
