"""Direct collocation on the nominal model (paper section 3.2, eq. 25): the input of ILC's
trial 0 (``init: dc``) and of the ``dc`` controller."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ilctrack.core.problem import TrackingProblem
from ilctrack.core.solve import solve


@dataclass(frozen=True)
class CollocationPlan:
    """Plain data of a ``collocation:`` section: output ``positions[i]`` (noutputs) to reach
    at sample ``steps[i]``, the terminal state x_N and the cvxpy backend."""

    steps: tuple[int, ...]
    positions: tuple[tuple[float, ...], ...]
    terminal_state: np.ndarray
    solver: str


def waypoint_steps(fractions, N: int) -> list[int]:
    """The sample index of each waypoint: round(fraction * N) (N/4, N/2, 3N/4 in the paper)."""
    return [int(round(fraction * N)) for fraction in fractions]


def direct_collocation(
    problem: TrackingProblem, plan: CollocationPlan
) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-energy input through the waypoints, eq. 25::

        min sum_k u_k^T u_k   s.t.  x_{k+1} = A x_k + B u_k  (nominal),
                                    u_min <= u_k <= u_max,
                                    C x_{s_i} = waypoint_i,  x_0 = x0,  x_N = x_goal.

    The paper writes the waypoints as states; they are positions (outputs), and the third
    is (-1, -1), not the (1, -1) printed once in the text. Returns ``u`` ``(N, ninputs)``
    and the planned states ``(N + 1, nstates)``; raises SolverFailure when infeasible.

    The answer depends on nothing but the problem's numbers, so it is kept for the few
    last problems solved in this process (``compare`` and the paper solve the same one
    for ILC-QP, ILC-LQR and ILC-MF's trial 0) and handed out as copies: the very arrays
    the solver returned, bit for bit.

    A nonlinear nominal model (``kind: ode``) has its own NLP, the RK4 step as the
    transition: :func:`ilctrack.core.collocation_nlp.nonlinear_collocation`.
    """
    if problem.linearised:
        from ilctrack.core.collocation_nlp import nonlinear_collocation

        return nonlinear_collocation(problem, plan)
    key = _problem_key(problem, plan)
    kept = _SOLVED.get(key)
    if kept is None:
        kept = _solve_collocation(problem, plan)
        if len(_SOLVED) >= _SOLVED_KEPT:
            _SOLVED.pop(next(iter(_SOLVED)))  # the oldest
        _SOLVED[key] = kept
    return kept[0].copy(), kept[1].copy()


_SOLVED: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
_SOLVED_KEPT = 8


def _problem_key(problem: TrackingProblem, plan: CollocationPlan) -> tuple:
    """Every number eq. 25 is built from, exactly (array bytes, not rounded)."""
    model = problem.nominal
    arrays = (model.A, model.B, model.C, problem.x0, plan.terminal_state)
    exact = tuple((a.shape, a.dtype.str, np.ascontiguousarray(a).tobytes()) for a in arrays)
    limits = None if problem.input_limits is None else tuple(map(float, problem.input_limits))
    return (exact, problem.N, tuple(plan.steps), plan.positions, limits, plan.solver)


def _solve_collocation(
    problem: TrackingProblem, plan: CollocationPlan
) -> tuple[np.ndarray, np.ndarray]:
    import cvxpy as cp

    model, N = problem.nominal, problem.N
    x = cp.Variable((N + 1, model.nstates))
    u = cp.Variable((N, model.ninputs))
    constraints = [
        x[0] == problem.x0,
        x[1:] == x[:-1] @ model.A.T + u @ model.B.T,
        x[N] == plan.terminal_state,
    ]
    for step, position in zip(plan.steps, plan.positions, strict=True):
        constraints.append(model.C @ x[step] == np.asarray(position, dtype=float))
    if problem.input_limits is not None:
        low, high = problem.input_limits
        constraints += [u >= low, u <= high]
    qp = cp.Problem(cp.Minimize(cp.sum_squares(u)), constraints)
    solve(qp, plan.solver, "direct collocation", precise=True)
    return np.asarray(u.value), np.asarray(x.value)


def initial_input(problem: TrackingProblem, init: str) -> np.ndarray:
    """The input of a learning law's trial 0: ``dc`` (collocation) or ``zeros``."""
    if init == "dc":
        assert problem.collocation is not None  # build.py refuses init: dc without it
        return direct_collocation(problem, problem.collocation)[0]
    return np.zeros((problem.N, problem.nominal.ninputs))
