"""``ilc_constrained``: ILC that respects the input limits. Each trial solves, on the
nominal model G::

    du_k = argmin ||e_k - G du||_Q^2 + ||du||_R^2 + ||u_k + du||_S^2
           s.t.  input_limits[0] <= u_k + du <= input_limits[1]
                 |(u_k + du)[t+1] - (u_k + du)[t]| <= rate_limit      (per sample, optional)
                 output_limits[0] <= y_k + G du <= output_limits[1]   (optional)
    u_{k+1} = u_k + alpha du_k,   0 < alpha <= 1

Q = diag(q) over every sample (one weight per output), R, S one weight per input; the
predicted output y_k + G du is the nominal model's. u_k and u_k + du both lie in the
box, so does u_k + alpha du. Trial 0 is the law's initial input clipped to the box (the
collocation plan is inside it already; a clipped ``init`` may break the rate limit in
trial 0 only). With ``q_filter`` the filtered input is clipped back into the box too.

The problem is built once in cvxpy with e_k, u_k and y_k as Parameters (DPP) and
re-solved, warm-started, every trial; a failed solve (an empty constraint set reports
``infeasible``) stops the run with status ``solver_failed`` and that solver status.

Fixed point: du = 0 is optimal at u* exactly when u* satisfies the variational
inequality  (S u* - G^T Q e(u*))^T (v - u*) >= 0  for every feasible v, with
e(u) = r - G_actual u - d the actual error (R does not enter). When G_actual = c G
(c > 0, the paper's setup: c = 0.8), G^T Q e = G_actual^T Q e / c and u* is the
minimiser of ||r - d - G_actual u||_Q^2 + c ||u||_S^2 over the feasible inputs: with
S = 0, the box-constrained least-squares optimum of the actual plant. In general u* is
that optimum only when G^T Q G_actual is a positive multiple of G_actual^T Q G_actual.
Diagnostics per update: ``step`` max |alpha du| and ``predicted_error`` the nominal
model's ||e_k - G du||_Q.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, field_validator

from ilctrack.core.protocol import State, Trial, Update

from ilctrack.controllers.base import LawDoc, LawSpec
from ilctrack.core.collocation import initial_input
from ilctrack.controllers.ilc_norm_optimal import check_levels, lifted_weights
from ilctrack.core.operators import DenseLifted
from ilctrack.core.problem import TrackingProblem
from ilctrack.config.schema import LearningConfig, Levels, Number, SolverName
from ilctrack.core.signals import lift, unlift
from ilctrack.core.solve import solve


class ILCConstrainedConfig(LearningConfig):
    """Constrained ILC: a QP on the nominal model per trial, inside input_limits."""

    kind: Literal["ilc_constrained"] = "ilc_constrained"
    Q: Levels = Field(1.0, description="Error weight: one number or one per output (> 0).")
    R: Levels = Field(0.0, description="Input-change weight: one or one per input (>= 0).")
    S: Levels = Field(0.0, description="Input weight on u_k + du: one or one per input (>= 0).")
    alpha: Number = Field(1.0, gt=0, le=1, description="Step on du: u_{k+1} = u_k + alpha du.")
    rate_limit: Number | None = Field(
        None, gt=0, description="Bound on |u[t+1] - u[t]| per sample, every input; none."
    )
    output_limits: tuple[Number, Number] | None = Field(
        None, description="[min, max] on the predicted output y_k + G du, every output."
    )
    solver: SolverName = Field("clarabel", description="cvxpy solver backend.")

    @field_validator("output_limits")
    @classmethod
    def _ordered(cls, limits):
        if limits is not None and limits[0] > limits[1]:
            raise ValueError(f"min must not exceed max, got [{limits[0]}, {limits[1]}]")
        return limits


Config = ILCConstrainedConfig  # the name every law module gives its config model


class ConstrainedLaw:

    def __init__(self, problem: TrackingProblem, params: Config) -> None:
        import cvxpy as cp

        model, N = problem.nominal, problem.N
        m, p = model.ninputs, model.noutputs
        self.problem = problem
        self.G = problem.G
        self.init = params.init
        self.alpha = params.alpha
        self.solver = params.solver
        self.limits = problem.input_limits
        self.max_trials = params.max_iterations + 1
        self._ninputs = m
        G = self.G.matrix  # cvxpy takes the matrix; the problem is compiled once
        q = np.sqrt(lifted_weights(params.Q, p, N))
        r = np.sqrt(lifted_weights(params.R, m, N))
        s = np.sqrt(lifted_weights(params.S, m, N))
        self._q = q
        self._e = cp.Parameter(N * p, name="e")
        self._u = cp.Parameter(N * m, name="u")
        self._y = cp.Parameter(N * p, name="y")
        self._du = cp.Variable(N * m, name="du")
        # the predicted output change G du as a variable of its own: the dense G enters
        # the problem once, not in the cost and the output bounds (N = 470: 20x faster)
        dy = cp.Variable(N * p, name="dy")
        u_next = self._u + self._du
        constraints = [dy == G @ self._du]
        cost = cp.sum_squares(cp.multiply(q, self._e - dy))
        if np.any(r):
            cost += cp.sum_squares(cp.multiply(r, self._du))
        if np.any(s):
            cost += cp.sum_squares(cp.multiply(s, u_next))
        if self.limits is not None:
            constraints += [u_next >= self.limits[0], u_next <= self.limits[1]]
        if params.rate_limit is not None and N > 1:
            # time-major lifting: sample t of input i is entry t m + i
            rate = u_next[m:] - u_next[:-m]
            constraints += [rate <= params.rate_limit, rate >= -params.rate_limit]
        if params.output_limits is not None:
            y_next = self._y + dy
            low, high = params.output_limits
            constraints += [y_next >= low, y_next <= high]
        self._qp = cp.Problem(cp.Minimize(cost), constraints)

    def start(self):
        u = initial_input(self.problem, self.init)
        if self.limits is not None:
            u = np.clip(u, *self.limits)
        return u, {"updates": 0}

    def requests(self, state: State, trial: Trial, measured):
        return ()

    def update(self, state: State, trial: Trial, measured) -> Update:
        count = int(state["updates"]) + 1
        e = lift(trial.e)
        self._e.value = e
        self._u.value = lift(trial.u)
        self._y.value = lift(trial.y)
        solve(self._qp, self.solver, f"ILC-constrained update {count}")
        du = self.alpha * np.asarray(self._du.value)
        u = trial.u + unlift(du, self._ninputs)
        if self.limits is not None:  # the solver meets the box to its tolerance; make it exact
            u = np.clip(u, *self.limits)
        predicted = float(np.linalg.norm(self._q * (e - self.G.matvec(du / self.alpha))))
        return Update(
            u, {"updates": count}, {"step": float(np.abs(du).max()), "predicted_error": predicted}
        )


def check(params: Config, problem: TrackingProblem) -> None:
    model = problem.nominal
    check_levels(params.Q, model.noutputs, "controller.Q", "output")
    check_levels(params.R, model.ninputs, "controller.R", "input", positive=False)
    check_levels(params.S, model.ninputs, "controller.S", "input", positive=False)
    # one dense QP per update: refused above the dense size (no sparse formulation yet)
    DenseLifted.check_dense(problem.N, model.ninputs, model.noutputs, "ilc_constrained")
    if problem.input_limits is None and params.rate_limit is None and params.output_limits is None:
        raise ValueError(
            "controller.kind: ilc_constrained needs a constraint: set input_limits, "
            "controller.rate_limit or controller.output_limits"
        )


def build(params: Config, problem: TrackingProblem) -> ConstrainedLaw:
    return ConstrainedLaw(problem, params)


SPEC = LawSpec(
    kind="ilc_constrained",
    doc=LawDoc(
        label="ILC-C",
        summary="ILC as a constrained QP per trial: the input change the nominal model says "
    "best cancels the error inside the input (rate, output) limits",
        equation="u_{k+1} = u_k + alpha argmin{||e_k - G du||_Q^2 + ||du||_R^2 + ||u_k + du||_S^2 "
    ": u_k + du in input_limits, rate and output limits}",
        model_required="nominal model (G_nominal)",
        plant_access="one open-loop trial per update",
    ),
    config=Config,
    build=build,
    check=check,
    enforces_limits=True,
)
