"""Direct collocation on a nonlinear nominal model (paper eq. 25 with the RK4 ZOH step of
:mod:`ilctrack.core.nonlinear` as the transition), solved by IPOPT through CasADi.

    min  sum_k u_k^T u_k
    s.t. x_{k+1} = F(x_k, u_k)        (k = 0 .. N-1, the model's RK4 ZOH step),
         x_0 = x0,  x_N = x_goal,
         h(x_{s_i}) = waypoint_i      (the outputs at the waypoint samples),
         u_min <= u_k <= u_max.

Multiple shooting: the states ``X`` ``(N + 1, nstates)`` and inputs ``U`` ``(N, ninputs)``
are all variables, so each equality involves one step and IPOPT's Newton steps see the
sparse structure (``F.map(N)`` is one CasADi call over the trial). Every state is a
decision variable, which is what lets the path pass through waypoints a simulation from a
poor initial input would miss by far (single shooting on the arm from rest: the
sensitivity of the end state to the first torques grows with the swing).

The answer is a local optimum of a nonconvex problem, started from the model's own
zero-input trajectory. Solver outcomes map onto :class:`~ilctrack.core.solve.SolveStatus`
as the linear path's do: IPOPT's ``Solve_Succeeded`` with every constraint met to
``FEASIBILITY_TOLERANCE`` is ``optimal``; ``Infeasible_Problem_Detected`` (a local
infeasibility certificate) is ``infeasible``; ``Solved_To_Acceptable_Level``, an iteration
limit, or a solution whose constraints are violated beyond the tolerance is
``inaccurate``; anything else (NaN in the model, a restoration failure) is
``solver_error``, with IPOPT's own status in the message.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from ilctrack.core.solve import SolverFailure, SolveStatus

if TYPE_CHECKING:
    from ilctrack.core.collocation import CollocationPlan
    from ilctrack.core.problem import TrackingProblem

# IPOPT's tolerance on the scaled KKT error and on the constraint violation; the planned
# path must meet the dynamics and the waypoints to this after the solve, or the answer is
# "inaccurate" (tests hold the path to an independent integration at 1e-6).
FEASIBILITY_TOLERANCE = 1e-9
MAX_IPOPT_ITERATIONS = 500

_IPOPT_STATUS = {
    "Solve_Succeeded": SolveStatus.OPTIMAL,
    "Solved_To_Acceptable_Level": SolveStatus.INACCURATE,
    "Maximum_Iterations_Exceeded": SolveStatus.INACCURATE,
    "Maximum_CpuTime_Exceeded": SolveStatus.INACCURATE,
    "Infeasible_Problem_Detected": SolveStatus.INFEASIBLE,
    "Diverging_Iterates": SolveStatus.UNBOUNDED,
}


def problem_key(problem: TrackingProblem, plan: CollocationPlan) -> tuple:
    """Everything the NLP is built from, for :func:`ilctrack.core.collocation.
    direct_collocation`'s kept answers (``compare`` of configs with the same model solves
    it once): the model's CasADi functions (serialised), its parameter values, dt and
    substeps, x0, N, the plan and the input limits."""
    model = problem.nominal
    limits = None if problem.input_limits is None else tuple(map(float, problem.input_limits))
    return (
        "nlp",
        model.model.f.serialize(),
        model.model.h.serialize(),
        model.model.parameter_values.tobytes(),
        model.dt,
        model.substeps,
        np.ascontiguousarray(problem.x0, dtype=float).tobytes(),
        problem.N,
        tuple(plan.steps),
        plan.positions,
        np.ascontiguousarray(plan.terminal_state, dtype=float).tobytes(),
        limits,
    )


def nonlinear_collocation(
    problem: TrackingProblem, plan: CollocationPlan
) -> tuple[np.ndarray, np.ndarray]:
    """The minimum-energy input through the waypoints on the nonlinear nominal model
    (module docstring): ``u`` ``(N, ninputs)`` and the planned states ``(N + 1, nstates)``
    (``x_0 ... x_N``), whose outputs are ``nominal.outputs(x[1:])``. Raises SolverFailure
    ("direct collocation", status) unless IPOPT solved it (the statuses above)."""
    return _solve(problem, plan)


def _solve(problem: TrackingProblem, plan: CollocationPlan) -> tuple[np.ndarray, np.ndarray]:
    model, N = problem.nominal, problem.N
    n, m = model.nstates, model.ninputs
    x0 = np.asarray(problem.x0, dtype=float)
    X = ca.MX.sym("X", n, N + 1)  # columns x_0 .. x_N
    U = ca.MX.sym("U", m, N)
    step = model.F.map(N)
    # paper eq. 25 with the nonlinear transition: x_{k+1} - F(x_k, u_k) = 0
    dynamics = X[:, 1:] - step(X[:, :-1], U)
    equalities = [ca.vec(dynamics), X[:, 0] - x0, X[:, N] - plan.terminal_state]
    for sample, position in zip(plan.steps, plan.positions, strict=True):
        equalities.append(model.H(X[:, sample]) - np.asarray(position, dtype=float))
    g = ca.vertcat(*equalities)
    decision = ca.vertcat(ca.vec(X), ca.vec(U))
    objective = ca.sumsqr(U)
    low, high = (-np.inf, np.inf) if problem.input_limits is None else problem.input_limits
    lbx = np.r_[np.full(n * (N + 1), -np.inf), np.full(m * N, float(low))]
    ubx = np.r_[np.full(n * (N + 1), np.inf), np.full(m * N, float(high))]
    options = {
        "print_time": False,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",  # no banner
        "ipopt.tol": FEASIBILITY_TOLERANCE,
        "ipopt.constr_viol_tol": FEASIBILITY_TOLERANCE,
        "ipopt.max_iter": MAX_IPOPT_ITERATIONS,
    }
    solver = ca.nlpsol("collocation", "ipopt", {"x": decision, "f": objective, "g": g}, options)
    # start from the model's own motion under zero input, clipped into the limits
    u_start = np.clip(np.zeros((N, m)), low, high)
    with np.errstate(all="ignore"):
        x_start = model.simulate(u_start, x0)[0]
    if not np.all(np.isfinite(x_start)):
        x_start = np.tile(x0, (N + 1, 1))
    start = np.r_[x_start.reshape(-1), u_start.reshape(-1)]
    try:
        solution = solver(x0=start, lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0)
    except RuntimeError as exc:  # CasADi raises on NaN in the model's evaluation
        raise SolverFailure(
            "direct collocation", SolveStatus.ERROR, str(exc).splitlines()[0]
        ) from None
    ipopt_status = solver.stats().get("return_status", "unknown")
    status = _IPOPT_STATUS.get(ipopt_status, SolveStatus.ERROR)
    values = np.asarray(solution["x"]).reshape(-1)
    x = values[: n * (N + 1)].reshape(N + 1, n)
    u = values[n * (N + 1) :].reshape(N, m)
    violation = float(np.max(np.abs(np.asarray(solution["g"])))) if g.shape[0] else 0.0
    if status is SolveStatus.OPTIMAL and not violation <= 10 * FEASIBILITY_TOLERANCE:
        status = SolveStatus.INACCURATE
    if status is not SolveStatus.OPTIMAL:
        raise SolverFailure(
            "direct collocation",
            status,
            f"IPOPT on the nonlinear nominal model: {ipopt_status}, largest constraint "
            f"violation {violation:.2g}",
        )
    return u, x
