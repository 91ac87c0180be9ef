"""``ilc_norm_optimal``: norm-optimal ILC (Amann, Owens and Rogers 1996)::

    du = argmin ||e_k - G du||_Q^2 + ||du||_R^2 = (G^T Q G + R)^{-1} G^T Q e_k
    u_{k+1} = u_k + du

on the nominal model G, with Q = diag(q) over every sample (one weight per output) and
R = diag(r) (one weight per input). Lifted, du = L e_k with L = (G^T Q G + R)^{-1} G^T Q,
so e_{k+1} = (I - G_actual L) e_k (eq. 44).

Monotone convergence: when G_actual = G, I - G L = (I + G R^{-1} G^T Q)^{-1}, and
||e_{k+1}||_Q <= ||e_k||_Q / (1 + sigma_min^2) (sigma_min the least singular value of
Q^{1/2} G R^{-1/2}): the Q-norm of the error falls at every trial whatever the weights.
Under mismatch it falls monotonically in the Q-norm when ||Q^{1/2} (I - G_actual L)
Q^{-1/2}||_2 < 1; ``check-contraction`` reports ||I - G_actual L|| for this law (its
``law_operator``), which is that condition when q is one number for every output.

The gain is applied from a Cholesky factorisation of G^T Q G + R made once per run on the
dense G (``_dense_gain``), and above the dense size by conjugate gradients on the operator
(``_operator_gain``: G^T Q G + R applied by two simulations, tolerance 1e-13).
Diagnostic per update: ``predicted_error_ratio`` ||e_k - G du||_Q / ||e_k||_Q, the
nominal model's prediction of the next error.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import scipy.linalg
from pydantic import Field

from ilctrack.controllers.base import LawSpec, State, Trial, Update
from ilctrack.controllers.collocation import initial_input
from ilctrack.problem import TrackingProblem
from ilctrack.schema import LearningConfig, Levels
from ilctrack.signals import lift, unlift


class ILCNormOptimalConfig(LearningConfig):
    """Norm-optimal ILC: du = (G^T Q G + R)^{-1} G^T Q e_k on the nominal model."""

    kind: Literal["ilc_norm_optimal"] = "ilc_norm_optimal"
    Q: Levels = Field(1.0, description="Error weight: one number or one per output (> 0).")
    R: Levels = Field(1e-6, description="Input-change weight: one number or one per input (> 0).")


Config = ILCNormOptimalConfig  # the name every law module gives its config model


def lifted_weights(levels: float | list[float], width: int, N: int) -> np.ndarray:
    """The diagonal ``(N width,)`` of a per-channel weight over every sample, time-major
    (ilctrack.signals)."""
    per_channel = np.broadcast_to(np.asarray(levels, dtype=float), (width,))
    return np.tile(per_channel, N)


def check_levels(levels, width: int, field: str, what: str, positive: bool = True) -> None:
    values = levels if isinstance(levels, list) else [levels]
    if isinstance(levels, list) and len(levels) != width:
        raise ValueError(
            f"{field}: must be one number or one per {what} ({width}), got {len(levels)}"
        )
    if any((v <= 0) if positive else (v < 0) for v in values):
        raise ValueError(f"{field}: must be {'> 0' if positive else '>= 0'}, got {levels}")


def _dense_gain(G: np.ndarray, q: np.ndarray, r: np.ndarray):
    """(G^T Q G + R) factored once; ``apply(e)`` returns L e. Dense: G is a matrix here
    (to move to an operator path, solve G^T Q G + R with conjugate gradients)."""
    H = G.T @ (q[:, None] * G)
    H[np.diag_indices_from(H)] += r
    factor = scipy.linalg.cho_factor(H, check_finite=False)

    def apply(e: np.ndarray) -> np.ndarray:
        return scipy.linalg.cho_solve(factor, G.T @ (q * e), check_finite=False)

    return apply


def _operator_gain(G, q: np.ndarray, r: np.ndarray):
    """``apply(e)`` returns L e = (G^T Q G + R)^{-1} G^T Q e by conjugate gradients on the
    operator G (matvec, rmatvec): nothing of size (N m)^2 is formed."""
    import scipy.sparse.linalg as spla

    from ilctrack.solve import SolverFailure, SolveStatus

    n = len(r)
    normal = spla.LinearOperator(
        (n, n), matvec=lambda x: G.rmatvec(q * G.matvec(x)) + r * x, dtype=float
    )

    def apply(e: np.ndarray) -> np.ndarray:
        rhs = G.rmatvec(q * e)
        du, info = spla.cg(normal, rhs, rtol=1e-13, atol=0.0, maxiter=20000)
        if info != 0:
            raise SolverFailure(
                "ILC norm-optimal update",
                SolveStatus.INACCURATE,
                f"conjugate gradients did not reach 1e-13 in {info} iterations",
            )
        return du

    return apply


class NormOptimalLaw:
    def __init__(self, problem: TrackingProblem, *, Q, R, init: str, max_iterations: int):
        model, N = problem.nominal, problem.N
        self.problem = problem
        self.G = problem.G
        self.init = init
        self.max_trials = max_iterations + 1
        self.q = lifted_weights(Q, model.noutputs, N)
        self.r = lifted_weights(R, model.ninputs, N)
        if problem.dense:
            self._gain = _dense_gain(self.G.matrix, self.q, self.r)
        else:
            self._gain = _operator_gain(self.G, self.q, self.r)
        self._ninputs = model.ninputs

    def start(self):
        return initial_input(self.problem, self.init), {}

    def requests(self, state: State, trial: Trial):
        return ()

    def update(self, state: State, trial: Trial, measured) -> Update:
        e = lift(trial.e)
        du = self._gain(e)
        predicted = e - self.G.matvec(du)
        size = float(np.sqrt(e @ (self.q * e)))
        ratio = float(np.sqrt(predicted @ (self.q * predicted))) / max(size, np.finfo(float).tiny)
        return Update(trial.u + unlift(du, self._ninputs), state, {"predicted_error_ratio": ratio})


def check(params: Config, problem: TrackingProblem) -> None:
    model = problem.nominal
    check_levels(params.Q, model.noutputs, "controller.Q", "output")
    check_levels(params.R, model.ninputs, "controller.R", "input")
    type(problem.G).check_size(problem.N, model.ninputs, model.noutputs, "ilc_norm_optimal")


def build(params: Config, problem: TrackingProblem) -> NormOptimalLaw:
    return NormOptimalLaw(
        problem, Q=params.Q, R=params.R, init=params.init, max_iterations=params.max_iterations
    )


def learning_matrix(params: Config, problem: TrackingProblem) -> np.ndarray:
    """L = (G^T Q G + R)^{-1} G^T Q, dense."""
    model, N = problem.nominal, problem.N
    G = problem.G.matrix
    q = lifted_weights(params.Q, model.noutputs, N)
    r = lifted_weights(params.R, model.ninputs, N)
    H = G.T @ (q[:, None] * G) + np.diag(r)
    return np.linalg.solve(H, G.T * q)


SPEC = LawSpec(
    kind="ilc_norm_optimal",
    label="ILC-NO",
    summary="norm-optimal ILC (Amann, Owens, Rogers): the input change minimising "
    "||e - G du||_Q^2 + ||du||_R^2 on the nominal model",
    equation="u_{k+1} = u_k + (G^T Q G + R)^{-1} G^T Q e_k",
    model_required="nominal model (G_nominal)",
    plant_access="one open-loop trial per update",
    config=Config,
    build=build,
    check=check,
    learning_matrix=learning_matrix,
)
