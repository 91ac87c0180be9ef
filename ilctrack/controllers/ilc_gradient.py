"""``ilc_gradient``: steepest-descent ILC on the nominal model (Owens, Hatonen, Daley)::

    du = beta G^T e_k,   u_{k+1} = u_k + du,   beta = beta_fraction / sigma_max(G)^2

the gradient step of ||e||^2 / 2 with G the nominal lifted model. With G_actual = G,
e_{k+1} = (I - beta G G^T) e_k and ||e||_2 falls at every trial exactly when
0 < beta < 2 / sigma_max(G)^2: ``beta_fraction`` in (0, 2), and 1 (the default) is the
step that takes the largest mode to zero in one trial. Under mismatch the bound is that
of I - beta G_actual G^T, which ``check-contraction`` reports for this law.

sigma_max(G) is computed once per run from G's matvec and rmatvec (ARPACK through
scipy.sparse.linalg.svds), so the law never forms G^T G. Diagnostics per update:
``beta`` and ``beta_max`` = 2 / sigma_max(G)^2, the largest stable beta on the nominal
model.
"""

from __future__ import annotations

from typing import ClassVar, Literal

import numpy as np
from pydantic import Field

from ilctrack.config.schema import LearningConfig, Number
from ilctrack.controllers.base import IterationOperator, LawDoc, LawSpec
from ilctrack.core.collocation import initial_input
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.protocol import State, Trial, Update
from ilctrack.core.signals import lift, unlift


class ILCGradientConfig(LearningConfig):
    """Gradient ILC: du = beta G_nominal^T e_k, beta = beta_fraction / sigma_max(G)^2."""

    kind: Literal["ilc_gradient"] = "ilc_gradient"
    nonlinear_nominal: ClassVar[bool] = True  # see ScoredConfig
    beta_fraction: Number = Field(
        1.0,
        gt=0,
        lt=2,
        description="beta as a fraction of 1 / sigma_max(G)^2; stable on the nominal model "
        "below 2.",
    )


Config = ILCGradientConfig  # the name every law module gives its config model


def largest_singular_value(G) -> float:
    """sigma_max of the operator G (matvec, rmatvec), by ARPACK on G as a LinearOperator."""
    import scipy.sparse.linalg

    rows, cols = G.shape
    if min(rows, cols) < 3:  # ARPACK needs k < min(shape); tiny cases are exact
        dense = np.column_stack([G.matvec(col) for col in np.eye(cols)])
        return float(np.linalg.norm(dense, 2))
    op = scipy.sparse.linalg.LinearOperator(
        (rows, cols), matvec=G.matvec, rmatvec=G.rmatvec, dtype=float
    )
    v0 = np.ones(min(rows, cols))  # a fixed start: the same number every run
    sigma = scipy.sparse.linalg.svds(op, k=1, return_singular_vectors=False, v0=v0, tol=1e-10)
    return float(sigma[0])


class GradientLaw:
    def __init__(
        self, problem: TrackingProblem, *, beta_fraction: float, init: str, max_iterations: int
    ):
        self.problem = problem
        self.G = problem.lifted_for("adjoint")  # dense or simulated: the measured crossover
        self.init = init
        self.max_trials = max_iterations + 1
        self.beta_fraction = beta_fraction
        sigma = largest_singular_value(self.G)
        self.beta_max = 2.0 / sigma**2
        self.beta = beta_fraction / sigma**2
        self._ninputs = problem.nominal.ninputs

    def start(self):
        return initial_input(self.problem, self.init), {}

    def requests(self, state: State, trial: Trial, measured):
        return ()

    def update(self, state: State, trial: Trial, measured) -> Update:
        if self.problem.linearised:  # a nonlinear model: G of its linearisation at u_k
            self.G = self.problem.G_at(trial.u)
            sigma = largest_singular_value(self.G)
            self.beta_max, self.beta = 2.0 / sigma**2, self.beta_fraction / sigma**2
        du = self.beta * self.G.rmatvec(lift(trial.e))
        return Update(
            trial.u + unlift(du, self._ninputs),
            state,
            {"beta": self.beta, "beta_max": self.beta_max},
        )


def check(params: Config, problem: TrackingProblem) -> None:
    model = problem.nominal
    type(problem.G).check_size(problem.N, model.ninputs, model.noutputs, "ilc_gradient")


def build(params: Config, problem: TrackingProblem) -> GradientLaw:
    return GradientLaw(
        problem,
        beta_fraction=params.beta_fraction,
        init=params.init,
        max_iterations=params.max_iterations,
    )


def learning_matrix(params: Config, problem: TrackingProblem) -> np.ndarray:
    """L = beta G^T, dense."""
    sigma = largest_singular_value(problem.G)
    return params.beta_fraction / sigma**2 * problem.G.matrix.T


SPEC = LawSpec(
    kind="ilc_gradient",
    doc=LawDoc(
        label="ILC-GD",
        summary="steepest-descent ILC on the nominal model, step a fraction of the largest "
        "stable one",
        equation="u_{k+1} = u_k + beta G_nominal^T e_k,  0 < beta < 2 / sigma_max(G)^2",
        model_required="nominal model (G_nominal)",
        plant_access="one open-loop trial per update",
    ),
    config=Config,
    build=build,
    check=check,
    operator=IterationOperator(
        learning_matrix=learning_matrix,
    ),
)
