"""``ilc_qp``: ILC solved as a QP (paper section 3.3, eq. 26-31 with eq. 45)::

    u_{k+1} = u_k + du,   du = argmin du^T du  s.t.  G_nominal du = e_k

The paper prints b_eq = zeros (eq. 31), which gives du = 0; eq. 45 says the right-hand
side is e_k. The solution is the minimum-norm du = G_nominal^+ e_k (G_nominal^{-1} e_k when
square). ``solver: direct`` (the default) applies it from a factorisation of G_nominal made
once per run (above the dense size, :class:`~ilctrack.core.operators.SimulatedLifted`: a
simulation of the inverse system, any N); ``clarabel``, ``osqp`` and ``scs`` solve the QP
through cvxpy, built once with e_k as a Parameter and re-solved every trial. Diagnostic
per update: ``constraint_residual``, max |G du - e_k| / max |e_k|, how exactly the update
met eq. 45.
"""

from __future__ import annotations

from typing import ClassVar, Literal

import numpy as np
from pydantic import Field

from ilctrack.config.schema import LearningConfig
from ilctrack.controllers.base import IterationOperator, LawDoc, LawSpec, LearningLaw
from ilctrack.core.collocation import initial_input
from ilctrack.core.numerics import INVERSE_NOT_CHECKED, check_invertible_lifted
from ilctrack.core.operators import DenseLifted, SimulatedLifted
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.protocol import State, Trial, Update
from ilctrack.core.signals import lift, unlift
from ilctrack.core.solve import SolverFailure, SolveStatus, solve

# eps * cond(G) above this: rounding alone changes du by more than 0.1 % of itself.
MAX_RELATIVE_ROUNDING = 1e-3


class ILCQPConfig(LearningConfig):
    """ILC with du = argmin du^T du s.t. G_nominal du = e_k (paper eq. 26-31)."""

    kind: Literal["ilc_qp"] = "ilc_qp"
    nonlinear_nominal: ClassVar[bool] = True  # see ScoredConfig
    solver: Literal["direct", "clarabel", "osqp", "scs"] = Field(
        "direct",
        description="direct: G_nominal^+ e_k from a factorisation made once; "
        "clarabel | osqp | scs: the QP through cvxpy.",
    )


Config = ILCQPConfig  # the name every law module gives its config model


class QPLaw(LearningLaw):
    def __init__(self, problem: TrackingProblem, *, init: str, max_iterations: int, solver: str):
        self.problem = problem
        self.G = problem.lifted_for("solve")  # dense or simulated: the measured crossover
        if isinstance(self.G, SimulatedLifted) and problem.representation == "auto":
            # auto never trades a dense G that fits for an inverse system that blows up (a
            # zero outside the unit circle): that one stays dense, refused or not by its
            # own conditioning as before
            growth = problem.N * np.log(max(self.G.inverse_growth, 1.0))
            if not growth < np.log(1e8) and problem.dense:
                self.G = problem.G
        self.init = init
        self.solver = solver
        self.max_trials = max_iterations + 1
        self._ninputs = problem.nominal.ninputs
        if solver != "direct":
            import cvxpy as cp

            # cvxpy needs the matrix (check keeps it within the dense size)
            G = self.G.matrix if problem.dense_for("solve") else problem.nominal.lifted(problem.N)
            self._error = cp.Parameter(G.shape[0])
            self._du = cp.Variable(G.shape[1])
            self._qp = cp.Problem(
                cp.Minimize(cp.sum_squares(self._du)), [G @ self._du == self._error]
            )

    def start(self):
        return initial_input(self.problem, self.init), {"updates": 0}

    def _check_conditioning(self, update: int) -> None:
        """G_nominal^+ e is only as good as G's conditioning: refuse to apply an update
        whose rounding error alone would be large (whatever the solver says). The simulated
        G checks its inverse system's growth itself (operators.SimulatedLifted.solve)."""
        condition = self.G.condition_estimate()
        if condition is None:
            return
        if condition * np.finfo(float).eps > MAX_RELATIVE_ROUNDING:
            raise SolverFailure(
                f"ILC-QP update {update}",
                SolveStatus.ILL_CONDITIONED,
                f"G_nominal is ill-conditioned (1-norm condition number about "
                f"{condition:.2g}): rounding alone makes du = G_nominal^+ e_k meaningless, "
                "whichever solver is used; a sampled zero outside the unit circle (a "
                "relative degree above 1 at this dt) does this",
            )

    def delta(self, e: np.ndarray, update: int) -> np.ndarray:
        """du of eq. 45 for the lifted error ``e``."""
        if update == 1 or self.problem.linearised:
            self._check_conditioning(update)
        if self.solver == "direct":
            return self.G.solve(e)
        self._error.value = e
        solve(self._qp, self.solver, f"ILC-QP update {update}", precise=True)
        return np.asarray(self._du.value)

    def update(self, state: State, trial: Trial, measured) -> Update:
        e = lift(trial.e)
        count = int(state["updates"]) + 1
        if self.problem.linearised:  # a nonlinear model: eq. 45 on the model itself
            # the dense G_k's condition estimate where the LTI path would hold G dense for
            # solving (AUTO_DENSE_ROWS, cheap there); above it no (N p)^2 LU every update
            # (0.5 s at 2000 rows): the inversion's residual on the nonlinear model, which
            # rounding in an ill-conditioned inverse would spoil, is checked to rtol
            if self.problem.dense_for("solve"):
                self.G = self.problem.G_at(trial.u)
                self._check_conditioning(count)
            du, residual, steps, linearisations = self.problem.model_inversion(trial.u, trial.e)
            return Update(
                trial.u + du,
                {"updates": count},
                {
                    "constraint_residual": residual,
                    "model_newton_steps": float(steps),
                    "model_linearisations": float(linearisations),
                },
            )
        du = self.delta(e, count)
        scale = max(float(np.abs(e).max()), np.finfo(float).tiny)
        residual = float(np.abs(self.G.matvec(du) - e).max()) / scale
        return Update(
            trial.u + unlift(du, self._ninputs),
            {"updates": count},
            {"constraint_residual": residual},
        )


def check(params: Config, problem: TrackingProblem) -> None:
    model = problem.nominal
    m, p, N = model.ninputs, model.noutputs, problem.N
    if problem.linearised:  # a nonlinear model: its linearisation along the zero input
        if m != p:
            raise ValueError(
                f"controller.kind: ilc_qp on a nonlinear nominal model inverts its "
                f"linearisation, which needs ninputs = noutputs, got {m} and {p}"
            )
        problem.G.model.markov_check()
        if params.solver != "direct":
            raise ValueError(
                "controller.solver: ILC-QP on a nonlinear nominal model solves each update "
                "on its linearisation directly: use solver: direct"
            )
    else:
        check_invertible_lifted(model, problem.N, "ilc_qp", square=False)
    if params.solver != "direct":
        DenseLifted.check_dense(N, m, p, f"ilc_qp with solver {params.solver}")
    if not problem.dense_for("solve") and m != p:
        raise ValueError(
            f"controller.kind: ilc_qp on the simulated G (N = {N}, above the dense size) "
            f"inverts G_nominal by its inverse system, which needs ninputs = noutputs, got "
            f"{m} inputs and {p} outputs"
        )


def build(params: Config, problem: TrackingProblem) -> QPLaw:
    return QPLaw(
        problem, init=params.init, max_iterations=params.max_iterations, solver=params.solver
    )


SPEC = LawSpec(
    kind="ilc_qp",
    doc=LawDoc(
        label="ILC-QP",
        summary="minimum-norm input change that the nominal model says cancels the error",
        equation="u_{k+1} = u_k + argmin{|du|^2 : G_nominal du = e_k} = u_k + G_nominal^+ e_k",
        model_required="nominal model (G_nominal)",
        plant_access="one open-loop trial per update",
        validation_note=INVERSE_NOT_CHECKED,
    ),
    config=Config,
    build=build,
    check=check,
    operator=IterationOperator(
        inverts_nominal=True,
    ),
)
