"""Direct collocation on the nominal model (paper section 3.2, eq. 25)."""

from __future__ import annotations

import cvxpy as cp
import numpy as np

from ilctrack.config import Collocation
from ilctrack.problem import TrackingProblem
from ilctrack.solve import solve


def waypoint_steps(collocation: Collocation, N: int) -> list[int]:
    """The sample index of each waypoint: round(fraction * N) (N/4, N/2, 3N/4 in the paper)."""
    return [int(round(wp.fraction * N)) for wp in collocation.waypoints]


def direct_collocation(
    problem: TrackingProblem, collocation: Collocation
) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-energy input through the waypoints, eq. 25::

        min sum_k u_k^T u_k   s.t.  x_{k+1} = A x_k + B u_k  (nominal),
                                    u_min <= u_k <= u_max,
                                    C x_{s_i} = waypoint_i,  x_0 = x0,  x_N = x_goal.

    The paper writes the waypoints as states; they are positions (outputs), and the third
    is (-1, -1), not the (1, -1) printed once in the text. Returns ``u`` ``(N, ninputs)``
    and the planned states ``(N + 1, nstates)``; raises SolverFailure when infeasible.
    """
    model, N = problem.nominal, problem.N
    x = cp.Variable((N + 1, model.nstates))
    u = cp.Variable((N, model.ninputs))
    goal = (
        np.zeros(model.nstates)
        if collocation.terminal_state is None
        else np.asarray(collocation.terminal_state, dtype=float)
    )
    constraints = [
        x[0] == problem.x0,
        x[1:] == x[:-1] @ model.A.T + u @ model.B.T,
        x[N] == goal,
    ]
    for step, wp in zip(waypoint_steps(collocation, N), collocation.waypoints, strict=True):
        constraints.append(model.C @ x[step] == np.asarray(wp.position, dtype=float))
    if problem.input_limits is not None:
        low, high = problem.input_limits
        constraints += [u >= low, u <= high]
    qp = cp.Problem(cp.Minimize(cp.sum_squares(u)), constraints)
    solve(qp, collocation.solver, "direct collocation", precise=True)
    return np.asarray(u.value), np.asarray(x.value)
