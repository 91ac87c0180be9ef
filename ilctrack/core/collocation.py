"""Direct collocation on the nominal model (paper section 3.2, eq. 25): the input of ILC's
trial 0 (``init: dc``) and of the ``dc`` controller."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ilctrack.core.models import DiscreteStateSpace, propagate
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.solve import SolverFailure, SolveStatus, solve


@dataclass(frozen=True)
class CollocationPlan:
    """Plain data of a ``collocation:`` section: output ``positions[i]`` (noutputs) to reach
    at sample ``steps[i]``, the terminal state x_N and the solver (``direct``: a KKT solve,
    DAQP when a bound is active; ``clarabel``, ``osqp``, ``scs``: cvxpy's backends)."""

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
    ``plan.solver`` ``direct`` solves it without cvxpy (:func:`_solve_direct`); a cvxpy
    backend's name models it in cvxpy (:func:`_solve_cvxpy`, the reference).

    The answer depends on nothing but the problem's numbers, so it is kept for the few
    last problems solved in this process (``compare`` and the paper solve the same one
    for ILC-QP, ILC-LQR and ILC-MF's trial 0) and handed out as copies: the very arrays
    the solver returned, bit for bit.

    A nonlinear nominal model (``kind: ode``) has its own NLP, the RK4 step as the
    transition (:func:`ilctrack.core.collocation_nlp.nonlinear_collocation`), its answers
    kept alike.
    """
    if problem.linearised:
        from ilctrack.core import collocation_nlp

        key = collocation_nlp.problem_key(problem, plan)
        solve_plan = collocation_nlp.nonlinear_collocation
    else:
        key, solve_plan = _problem_key(problem, plan), _solve_collocation
    kept = _SOLVED.get(key)
    if kept is None:
        kept = solve_plan(problem, plan)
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
    if plan.solver == "direct":
        return _solve_direct(problem, plan)
    return _solve_cvxpy(problem, plan)


# DAQP holds the Hessian dense, (N m)^2 numbers: past this many inputs (N m) a problem whose
# bounds are active goes to the cvxpy reference (Clarabel, sparse) instead.
DAQP_MAX_INPUTS = 4000
# the cvxpy backend that decides what the direct path cannot
REFERENCE_BACKEND = "clarabel"
# Equality rows E u = b that leave more than this of b (relative to 1 + |b|) outside the
# range of E cannot be met: infeasible, as cvxpy's backends report it.
_INCONSISTENT = 1e-9


def waypoint_constraints(
    problem: TrackingProblem, plan: CollocationPlan
) -> tuple[np.ndarray, np.ndarray]:
    """The equality constraints of eq. 25 on the lifted input alone, ``E u = b``.

    With ``x_k = A^k x0 + sum_{j<k} A^{k-1-j} B u_j``, waypoint ``i`` at step ``s`` is the
    row block ``[C A^{s-1} B, ..., C B, 0, ..., 0]`` ``(p, N m)`` with right side
    ``position_i - C A^s x0``, and ``x_N = x_goal`` the block ``[A^{N-1} B, ..., B]``
    ``(n, N m)`` with ``x_goal - A^N x0`` (``u`` lifted time-major,
    :mod:`ilctrack.core.signals`). Returns ``E`` ``(q, N m)`` and ``b`` ``(q,)``.
    """
    model, N = problem.nominal, problem.N
    n, m = model.nstates, model.ninputs
    # A^k B, k = 0 ... N-1 (the Markov parameters of the state, by doubling)
    impulse = DiscreteStateSpace(A=model.A, B=model.B, C=np.eye(n), dt=model.dt)
    AkB = impulse.markov_parameters(N)
    x0 = np.asarray(problem.x0, dtype=float)

    def block(rows: np.ndarray, step: int) -> np.ndarray:
        """``rows @ [A^{step-1} B, ..., B, 0 ...]`` ``(len(rows), N m)``."""
        lagged = np.matmul(rows, AkB[:step][::-1])  # (step, r, m): column j is lag step-1-j
        out = np.zeros((rows.shape[0], N * m))
        out[:, : step * m] = lagged.transpose(1, 0, 2).reshape(rows.shape[0], step * m)
        return out

    E, b = [], []
    for step, position in zip(plan.steps, plan.positions, strict=True):
        E.append(block(model.C, step))
        b.append(
            np.asarray(position, dtype=float) - model.C @ np.linalg.matrix_power(model.A, step) @ x0
        )
    E.append(block(np.eye(n), N))
    b.append(np.asarray(plan.terminal_state, dtype=float) - np.linalg.matrix_power(model.A, N) @ x0)
    return np.vstack(E), np.concatenate(b)


def _solve_direct(problem: TrackingProblem, plan: CollocationPlan) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 25 without cvxpy. On the inputs alone it is ``min |u|^2 s.t. E u = b`` and the box
    (:func:`waypoint_constraints`). From the thin SVD ``E = U_r S_r V_r^T`` (rank r), the
    equalities are ``V_r^T u = S_r^{-1} U_r^T b`` (orthonormal rows, dependent ones
    dropped) and the minimum-norm solution ``u* = V_r S_r^{-1} U_r^T b`` (the KKT system's
    solution; Golub & Van Loan, Matrix Computations, sec. 5.5). When ``u*`` is inside the
    bounds it is the answer; otherwise DAQP solves ``min 1/2 u^T u`` with the equalities and
    the bounds, exact once its active set is right. Infeasible when b is not in the range
    of E, or DAQP finds no u in the box. Where DAQP cannot decide (it cycles on some
    infeasible problems) or the problem is too large for a dense solver, the cvxpy
    reference (``REFERENCE_BACKEND``) solves it, with its statuses."""
    import scipy.linalg

    model, N = problem.nominal, problem.N
    m = model.ninputs
    E, b = waypoint_constraints(problem, plan)
    if not (np.isfinite(E).all() and np.isfinite(b).all()):
        raise SolverFailure("direct collocation", SolveStatus.ERROR, "non-finite constraint data")
    U, s, Vt = scipy.linalg.svd(E, full_matrices=False)
    rank = int(np.sum(s > s[0] * max(E.shape) * np.finfo(float).eps)) if s.size and s[0] > 0 else 0
    Ub = U[:, :rank].T @ b
    outside = np.linalg.norm(b - U[:, :rank] @ Ub)
    if outside > _INCONSISTENT * (1.0 + np.linalg.norm(b)):
        raise SolverFailure("direct collocation", SolveStatus.INFEASIBLE)
    rows, rhs = Vt[:rank], Ub / s[:rank]  # V_r^T u = S_r^{-1} U_r^T b
    u = rows.T @ rhs
    limits = problem.input_limits
    if limits is not None and not (limits[0] <= u.min() and u.max() <= limits[1]):
        u = None if N * m > DAQP_MAX_INPUTS else _solve_daqp(rows, rhs, limits)
        if u is None:  # too large for a dense solver, or DAQP could not decide: the reference
            return _solve_cvxpy(problem, replace(plan, solver=REFERENCE_BACKEND))
    u = u.reshape(N, m)
    return u, propagate(model.A, model.B, u, problem.x0)


def _solve_daqp(
    rows: np.ndarray, rhs: np.ndarray, limits: tuple[float, float]
) -> np.ndarray | None:
    """``min 1/2 u^T u  s.t.  rows u = rhs,  lo <= u <= hi`` through DAQP (its simple
    bounds first, then the equality rows, sense 5); None when DAQP ends undecided."""
    import daqp

    size = rows.shape[1]
    lo, hi = float(limits[0]), float(limits[1])
    upper = np.concatenate((np.full(size, hi), rhs))
    lower = np.concatenate((np.full(size, lo), rhs))
    sense = np.concatenate((np.zeros(size, dtype=np.int32), np.full(rhs.size, 5, dtype=np.int32)))
    u, _, flag, _ = daqp.solve(
        np.eye(size),
        np.zeros(size),
        np.ascontiguousarray(rows),
        upper,
        lower,
        sense,
        primal_tol=1e-12,
        iter_limit=max(1000, 10 * (size + rhs.size)),
    )
    if flag == -1:  # infeasible, in the words cvxpy's backends use
        raise SolverFailure("direct collocation", SolveStatus.INFEASIBLE)
    if flag <= 0:
        # Cycling (-2) and the iteration limit (-4) decide nothing: DAQP cycled on random
        # problems that Clarabel proves infeasible (tests/test_collocation.py, seeds 1 and 5)
        return None
    return np.asarray(u)


def _solve_cvxpy(problem: TrackingProblem, plan: CollocationPlan) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 25 modelled in cvxpy with states and inputs as variables: the reference the direct
    path is tested against (``collocation: solver: clarabel | osqp | scs``)."""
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
