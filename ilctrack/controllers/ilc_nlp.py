"""``ilc_nlp``: two-step nonlinear ILC (Volckaert, Diehl and Swevers 2013, "Generalization
of norm optimal ILC for nonlinear systems with constraints", the approach of KU Leuven's
gILC). Each update solves two CasADi NLPs on the nominal model ``y_n`` (a ``kind: ode``
model's RK4 ZOH map, or an LTI model), the control NLP by multiple shooting::

    (a) estimation:  alpha_k = argmin ||y_k - y_n(u_k) - alpha||^2 + w_alpha ||alpha||^2
                                      + w_smooth ||alpha[t+1] - alpha[t]||^2
    (b) control:     u_{k+1} = argmin ||r - y_n(u) - alpha_k||^2 + w_du ||u - u_k||^2
                                      + w_u ||u||^2
                     s.t.  input_limits[0] <= u <= input_limits[1]
                           output_limits[0] <= y_n(u) + alpha_k <= output_limits[1]

with ``u`` ``(N, ninputs)``, ``y``, ``r``, ``alpha`` ``(N, noutputs)`` (the signal
convention of :mod:`ilctrack.core.signals`; the norms are sums over every sample and
channel). The corrected model ``y_n(u) + alpha_k`` reproduces the trial just measured
(step a) and the next input makes it meet the reference (step b).

Why the correction is on the outputs (gILC's choice) rather than the inputs
(``y_n(u + alpha)``): it exists for any numbers of inputs and outputs and any model,
where an input correction needs the model invertible along the trajectory (every
``C_t B_t``) and makes step (a) a model inversion; it absorbs any trial-invariant
output the model misses (a free response, the closed loop's response to its reference
inside ``mpc_ilc``), and step (a) stays a convex least-squares problem in ``alpha``
(``u_k`` is fixed). It is solved as an NLP all the same (IPOPT converges in one or two
iterations), one code path for both steps.

Relation to ILC-QP: with ``w_alpha = w_smooth = 0``, step (a) gives ``alpha_k = y_k -
y_n(u_k)``, and with ``w_du = w_u = 0``, no bounds active and a square model whose
linearisation is invertible, step (b) meets ``y_n(u_{k+1}) = r - alpha_k = y_n(u_k) +
e_k``: ILC-QP's constraint on the nonlinear model (paper eq. 45,
:meth:`~ilctrack.core.problem.TrackingProblem.invert_nominal`), so the two laws make the
same updates and reach the same fixed point e = 0 (for an LTI model, ``u_{k+1} = u_k +
G^{-1} e_k``). ``w_du > 0`` keeps that fixed point (at ``u_{k+1} = u_k`` the gradient of
(b) is ``-2 G_k^T e_k``, zero only at ``e_k = 0``: the norm-optimal form of the step)
and slows the approach; ``w_u > 0`` and ``w_alpha > 0`` move it (input cost; a shrunk
correction: with ``w_smooth = 0`` the fixed point has ``e = w_alpha / (1 + w_alpha)
(y_n(u) - y)``).

Both NLPs are built once (``nlpsol`` with the trial data as parameters) and warm-started
from the last input; the objective of each is divided by a scale of its data (max|y_k|,
max|e_k|) so that IPOPT's tolerance (``NLP_TOLERANCE``) is relative to it. The control
NLP keeps the states as variables (multiple shooting: the step ``F`` mapped over the trial
as equality constraints, a block-banded Jacobian) and its Hessian is the Gauss-Newton one.
A solve that ends neither ``Solve_Succeeded`` nor ``Solved_To_Acceptable_Level`` (the
rounding floor) stops the run ``solver_failed``.
Diagnostics per update: ``estimation_residual`` max|y_k - y_n(u_k) - alpha_k| /
max|y_k|, ``predicted_error`` max|r - y_n(u_{k+1}) - alpha_k| (what the corrected model
predicts for the next trial) and the IPOPT iteration counts ``estimation_iterations``,
``control_iterations``.
"""

from __future__ import annotations

from typing import ClassVar, Literal

import numpy as np
from pydantic import Field, field_validator

from ilctrack.config.schema import Integer, LearningConfig, Number
from ilctrack.controllers.base import IterationOperator, LawDoc, LawSpec
from ilctrack.core.collocation import initial_input
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.protocol import State, Trial, Update
from ilctrack.core.solve import SolverFailure, SolveStatus

# IPOPT's tolerance on the scaled problem (module docstring): its KKT error, the gradient of
# the objective over max|e_k| (control) or max|y_k| (estimation), so relative to the data;
# an "acceptable" stop (ACCEPTABLE_TOLERANCE, 5 iterates in a row) is where rounding of the
# model's outputs, about 1e-16 max|y|, is reached first (errors near 1e-9 of the outputs)
NLP_TOLERANCE = 1e-11
ACCEPTABLE_TOLERANCE = 1e-8
# the control NLP has N (nstates + ninputs) variables; IPOPT's sparse KKT solve (MUMPS) is
# linear in N for this banded structure, measured up to the numbers in docs/nonlinear.md
MAX_NLP_VARIABLES = 100_000


class ILCNLPConfig(LearningConfig):
    """Two-step nonlinear ILC: an estimation NLP fits an output correction alpha to the
    measured trial, a control NLP finds the next input on the corrected model."""

    kind: Literal["ilc_nlp"] = "ilc_nlp"
    nonlinear_nominal: ClassVar[bool] = True  # see ScoredConfig: the NLPs are on the model
    w_alpha: Number = Field(
        0.0, ge=0, description="Weight on ||alpha||^2 in the estimation NLP (0: none)."
    )
    w_smooth: Number = Field(
        0.0,
        ge=0,
        description="Weight on ||alpha[t+1] - alpha[t]||^2 in the estimation NLP (0: none).",
    )
    w_du: Number = Field(
        0.0, ge=0, description="Weight on ||u_{k+1} - u_k||^2 in the control NLP (0: none)."
    )
    w_u: Number = Field(
        0.0, ge=0, description="Weight on ||u_{k+1}||^2 in the control NLP (0: none)."
    )
    output_limits: tuple[Number, Number] | None = Field(
        None,
        description="[min, max] on the corrected prediction y_n(u_{k+1}) + alpha_k, every "
        "output and sample; none.",
    )
    max_nlp_iterations: Integer = Field(
        200, ge=1, le=10_000, description="Most IPOPT iterations of each NLP."
    )

    @field_validator("output_limits")
    @classmethod
    def _ordered(cls, limits):
        if limits is not None and limits[0] > limits[1]:
            raise ValueError(f"min must not exceed max, got [{limits[0]}, {limits[1]}]")
        return limits


Config = ILCNLPConfig  # the name every law module gives its config model


def _step_functions(model):
    """``(F, H)``: CasADi Functions of one step ``(x, u) -> x_next`` and of ``x -> y``, of
    an RK4 ``DiscreteOde`` (its own) or an LTI ``DiscreteStateSpace`` (its matrices)."""
    import casadi as ca

    if hasattr(model, "F"):
        return model.F, model.H
    x = ca.SX.sym("x", model.nstates)
    u = ca.SX.sym("u", model.ninputs)
    F = ca.Function("F", [x, u], [ca.mtimes(ca.DM(model.A), x) + ca.mtimes(ca.DM(model.B), u)])
    H = ca.Function("H", [x], [ca.mtimes(ca.DM(model.C), x)])
    return F, H


def _ipopt_options(max_iterations: int) -> dict:
    return {
        "print_time": False,
        "ipopt": {
            "print_level": 0,
            "sb": "yes",
            "tol": NLP_TOLERANCE,
            "acceptable_tol": ACCEPTABLE_TOLERANCE,
            "acceptable_iter": 5,
            "max_iter": max_iterations,
        },
    }


class NLPLaw:
    """The two NLPs of the module docstring, built once for the problem's model."""

    def __init__(self, problem: TrackingProblem, params: Config) -> None:
        import casadi as ca

        model, N = problem.nominal, problem.N
        n, m, p = model.nstates, model.ninputs, model.noutputs
        self.problem = problem
        self.params = params
        self.init = params.init
        self.max_trials = params.max_iterations + 1
        self._shape = (N, m, p)
        F, H = _step_functions(model)
        trial, outputs = F.mapaccum("trial", N), H.map(N)
        options = _ipopt_options(params.max_nlp_iterations)

        # (a) estimation: alpha (p N) given y_k - y_n(u_k) (p N); scale: max|y_k|
        alpha = ca.MX.sym("alpha", p, N)
        miss = ca.MX.sym("miss", p, N)
        scale_a = ca.MX.sym("scale")
        cost = ca.sumsqr(miss - alpha) + params.w_alpha * ca.sumsqr(alpha)
        if params.w_smooth and N > 1:
            cost += params.w_smooth * ca.sumsqr(alpha[:, 1:] - alpha[:, :-1])
        self._estimation = ca.nlpsol(
            "estimation",
            "ipopt",
            {"x": ca.vec(alpha), "p": ca.vertcat(ca.vec(miss), scale_a), "f": cost / scale_a},
            options,
        )

        # (b) control, multiple shooting: the states x_1 ... x_N (n N) and the inputs u
        # (m N) are the variables, x_{t+1} = F(x_t, u_t) equality constraints (from x0):
        # their Jacobian is block-banded, one mapped step Jacobian per sample, so a
        # solve costs O(N), where single shooting's dense dy/du costs O(N^2) sweeps
        # through the trial (the arm at N = 200: 30 s an update, measured)
        X = ca.MX.sym("x", n, N)
        u = ca.MX.sym("u", m, N)
        target = ca.MX.sym("target", p, N)
        u_last = ca.MX.sym("u_last", m, N)
        shift = ca.MX.sym("alpha", p, N)
        scale_c = ca.MX.sym("scale")
        x0 = ca.DM(np.asarray(problem.x0, float))
        previous = ca.horzcat(x0, X[:, :-1])
        defects = X - F.map(N)(previous, u)  # x_{t+1} - F(x_t, u_t), t = 0 ... N-1
        y = outputs(X)  # (p, N): y[k] = h(x_{k+1})
        cost = ca.sumsqr(target - y)
        if params.w_du:
            cost += params.w_du * ca.sumsqr(u - u_last)
        if params.w_u:
            cost += params.w_u * ca.sumsqr(u)
        w = ca.vertcat(ca.vec(X), ca.vec(u))
        constraints = [ca.vec(defects)]
        self._bounded_outputs = params.output_limits is not None
        if self._bounded_outputs:
            constraints.append(ca.vec(y + shift))  # the corrected prediction
        nlp = {
            "x": w,
            "p": ca.vertcat(ca.vec(target), ca.vec(u_last), ca.vec(shift), scale_c),
            "f": cost / scale_c,
            "g": ca.vertcat(*constraints),
        }
        # Gauss-Newton Hessian of the Lagrangian: the cost's 2 J^T J / scale (J = dy/dx,
        # block diagonal) and the weights, without the curvature of the dynamics and the
        # output constraints (no second derivatives of the RK4 map): constrained
        # Gauss-Newton, whose neglected terms vanish with the multipliers at a solution
        # that meets the reference. The optimality conditions use exact first derivatives.
        J = ca.jacobian(ca.vec(y), w)
        weight = ca.vertcat(ca.DM.zeros(n * N), ca.DM.ones(m * N) * (params.w_du + params.w_u))
        gauss_newton = 2 * (ca.mtimes(J.T, J) + ca.diag(weight)) / scale_c
        sigma = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", nlp["g"].shape[0])
        hessian = ca.Function(
            "gauss_newton",
            [w, nlp["p"], sigma, lam_g],
            [ca.triu(sigma * gauss_newton)],
            ["x", "p", "lam_f", "lam_g"],
            ["triu_hess_gamma_x_x"],
        )
        self._control = ca.nlpsol("control", "ipopt", nlp, {**options, "hess_lag": hessian})
        self._nstates = n
        u_only = ca.MX.sym("u", m, N)
        self._model_outputs = ca.Function("y_n", [u_only], [outputs(trial(x0, u_only))])

    def start(self):
        return initial_input(self.problem, self.init), {"updates": 0}

    def requests(self, state: State, trial: Trial, measured):
        return ()

    def model_output(self, u: np.ndarray) -> np.ndarray:
        """``y_n(u)`` ``(N, noutputs)`` of the compiled model (the NLPs' own map)."""
        return np.array(self._model_outputs(np.asarray(u, float).T)).T

    # CasADi's vec of a (channels, N) matrix is column-major: sample by sample, the
    # time-major lifting of ilctrack.core.signals, so an (N, channels) array's reshape(-1)
    @staticmethod
    def _checked(solver, what: str) -> int:
        stats = solver.stats()
        status = stats.get("return_status", "")
        if status not in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
            code = {
                "Infeasible_Problem_Detected": SolveStatus.INFEASIBLE,
                "Maximum_Iterations_Exceeded": SolveStatus.INACCURATE,
            }.get(status, SolveStatus.ERROR)
            raise SolverFailure(what, code, f"IPOPT: {status or 'no status'}")
        return int(stats.get("iter_count", 0))

    def estimate(self, u: np.ndarray, y: np.ndarray, what: str) -> tuple[np.ndarray, int]:
        """alpha_k ``(N, noutputs)`` of step (a) for the trial ``(u, y)``, and IPOPT's
        iteration count."""
        miss = y - self.model_output(u)
        scale = max(float(np.abs(y).max()), np.finfo(float).tiny)
        solution = self._estimation(x0=miss.reshape(-1), p=np.r_[miss.reshape(-1), scale])
        steps = self._checked(self._estimation, f"{what}, estimation NLP")
        N, _, p = self._shape
        return np.array(solution["x"]).reshape(N, p), steps

    def control(self, u: np.ndarray, alpha: np.ndarray, e: np.ndarray, what: str):
        """u_{k+1} ``(N, ninputs)`` of step (b) from the input ``u`` just run, the
        correction ``alpha`` and the trial's error ``e`` (for the scale), and IPOPT's
        iteration count."""
        N, m, p = self._shape
        reference = self.problem.reference
        scale = max(float(np.abs(e).max()), np.finfo(float).tiny)
        data = np.r_[(reference - alpha).reshape(-1), u.reshape(-1), alpha.reshape(-1), scale]
        n = self._nstates
        limits = self.problem.input_limits
        low_u, high_u = (-np.inf, np.inf) if limits is None else limits
        bounds = {
            "lbx": np.r_[np.full(N * n, -np.inf), np.full(N * m, low_u)],
            "ubx": np.r_[np.full(N * n, np.inf), np.full(N * m, high_u)],
            "lbg": np.zeros(N * n),
            "ubg": np.zeros(N * n),
        }
        if self._bounded_outputs:
            low, high = self.params.output_limits
            bounds["lbg"] = np.r_[bounds["lbg"], np.full(N * p, low)]
            bounds["ubg"] = np.r_[bounds["ubg"], np.full(N * p, high)]
        start = u if limits is None else np.clip(u, *limits)
        with np.errstate(all="ignore"):  # the start's states: the model under u_k
            states = self._simulate_states(start)
        guess = np.r_[states.reshape(-1), start.reshape(-1)]
        solution = self._control(x0=guess, p=data, **bounds)
        steps = self._checked(self._control, f"{what}, control NLP")
        u_next = np.array(solution["x"])[N * n :].reshape(N, m)
        if limits is not None:  # IPOPT meets its bounds to its tolerance; make them exact
            u_next = np.clip(u_next, *limits)
        return u_next, steps

    def _simulate_states(self, u: np.ndarray) -> np.ndarray:
        """x_1 ... x_N ``(N, nstates)`` of the nominal model under ``u`` from x0."""
        return self.problem.nominal.simulate(u, self.problem.x0)[0][1:]

    def update(self, state: State, trial: Trial, measured) -> Update:
        count = int(state["updates"]) + 1
        what = f"ILC-NLP update {count}"
        alpha, estimation_steps = self.estimate(trial.u, trial.y, what)
        u_next, control_steps = self.control(trial.u, alpha, trial.e, what)
        fitted = trial.y - self.model_output(trial.u) - alpha
        predicted = self.problem.reference - self.model_output(u_next) - alpha
        size = max(float(np.abs(trial.y).max()), np.finfo(float).tiny)
        return Update(
            u_next,
            {"updates": count},
            {
                "estimation_residual": float(np.abs(fitted).max()) / size,
                "predicted_error": float(np.abs(predicted).max()),
                "estimation_iterations": float(estimation_steps),
                "control_iterations": float(control_steps),
            },
        )


def check(params: Config, problem: TrackingProblem) -> None:
    model, N = problem.nominal, problem.N
    m = model.ninputs
    variables = N * (model.nstates + m)
    if variables > MAX_NLP_VARIABLES:
        raise ValueError(
            f"duration: ilc_nlp's control NLP has N (nstates + ninputs) = {variables} "
            f"variables (multiple shooting); at most {MAX_NLP_VARIABLES}: shorten duration "
            "or lengthen dt"
        )
    if problem.driven and (params.w_alpha or params.w_smooth or params.w_u):
        # inside mpc_ilc the correction also carries the closed loop's response to the
        # reference (the learned model has x0 = 0 and no reference input): shrinking it,
        # or the input, moves the fixed point by that response
        raise ValueError(
            "controller.w_alpha: ilc_nlp inside mpc_ilc learns on the closed loop, "
            "whose response to the reference only the correction alpha carries: use "
            "w_alpha = w_smooth = w_u = 0 there"
        )


def build(params: Config, problem: TrackingProblem) -> NLPLaw:
    return NLPLaw(problem, params)


SPEC = LawSpec(
    kind="ilc_nlp",
    doc=LawDoc(
        label="ILC-NLP",
        summary="two-step nonlinear ILC (Volckaert et al. 2013, gILC): an estimation NLP fits "
        "an output correction alpha to the measured trial, a control NLP inverts the "
        "corrected nominal model within input and output limits",
        equation="alpha_k = argmin ||y_k - y_n(u_k) - alpha||^2 + w_alpha ||alpha||^2;  "
        "u_{k+1} = argmin ||r - y_n(u) - alpha_k||^2 + w_du ||u - u_k||^2 + w_u ||u||^2",
        model_required="nominal model (y_n, nonlinear or linear)",
        plant_access="one open-loop trial per update",
    ),
    config=Config,
    build=build,
    check=check,
    enforces_limits=True,
    operator=IterationOperator(
        none_because="u_{k+1} solves a nonlinear program (weights, input and output "
        "limits): no single L. Without weights and with no limit active its update is "
        "ILC-QP's on the nonlinear model, whose local criterion is the eq. 47 figure beside"
    ),
)
