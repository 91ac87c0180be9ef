"""Solver outcomes as data: one status set for every cvxpy backend.

cvxpy models a problem once; the solver is an interchangeable backend. Whatever the
backend reports is mapped onto :class:`SolveStatus`; anything but ``optimal`` raises
:class:`SolverFailure`, so no caller can use the numbers of a failed solve.
"""

from __future__ import annotations

import warnings
from enum import StrEnum
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import cvxpy as cp


class SolveStatus(StrEnum):
    OPTIMAL = "optimal"
    INACCURATE = "inaccurate"
    INFEASIBLE = "infeasible"
    UNBOUNDED = "unbounded"
    ILL_CONDITIONED = "ill_conditioned"  # the data make any solution untrustworthy
    ERROR = "solver_error"


# cvxpy's status strings (cp.OPTIMAL, ...), spelt out so that importing this module does
# not import cvxpy (about a second); a test checks them against cvxpy's constants.
_STATUS = {
    "optimal": SolveStatus.OPTIMAL,
    "optimal_inaccurate": SolveStatus.INACCURATE,
    "infeasible": SolveStatus.INFEASIBLE,
    "infeasible_inaccurate": SolveStatus.INFEASIBLE,
    "unbounded": SolveStatus.UNBOUNDED,
    "unbounded_inaccurate": SolveStatus.UNBOUNDED,
    "user_limit": SolveStatus.INACCURATE,  # stopped at an iteration or time limit
}

# Tight tolerances: ilctrack's numbers are checked against closed forms.
_OPTIONS = {
    "clarabel": {
        "solver": "CLARABEL",
        "tol_gap_abs": 1e-10,
        "tol_gap_rel": 1e-10,
        "tol_feas": 1e-10,
        "tol_ktratio": 1e-8,
    },
    "osqp": {
        "solver": "OSQP",
        "eps_abs": 1e-10,
        "eps_rel": 1e-10,
        "max_iter": 200_000,
        "polishing": True,
    },
    "scs": {"solver": "SCS", "eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200_000},
}


class SolverFailure(RuntimeError):
    """A solve that did not end ``optimal``; ``status`` says how it ended."""

    def __init__(self, what: str, status: SolveStatus, detail: str = "") -> None:
        self.status = status
        if status is SolveStatus.ILL_CONDITIONED:  # found by ilctrack, not by a solver
            message = f"{what}: ill-conditioned"
        else:
            message = f"{what}: the solver reported {status.value}"
        super().__init__(f"{message} ({detail})" if detail else message)


# For ill-conditioned problems: Clarabel's iterative refinement run to convergence (stop
# ratio 1). On the paper's ILC-QP, whose G_nominal has condition number 1.5e6, it takes
# du from 5e-7 to 5.5e-9 relative error against G^{-1} e on trial 0's error, and to
# 8e-12 on a random one (measured); it triples the time of a small well-conditioned
# MPC step (2.4 -> 7.5 ms), which does not need it.
_PRECISE = {
    "clarabel": {
        "iterative_refinement_max_iter": 100,
        "iterative_refinement_reltol": 1e-18,
        "iterative_refinement_abstol": 1e-18,
        "iterative_refinement_stop_ratio": 1.0,
    },
}


def solve(problem: cp.Problem, solver: str, what: str, precise: bool = False) -> None:
    """Solve ``problem`` with the named backend (warm-started where it can be);
    ``precise`` refines the solution as far as the backend can."""
    import cvxpy as cp

    options = {**_OPTIONS[solver], **(_PRECISE.get(solver, {}) if precise else {})}
    try:
        # cvxpy warns "Solution may be inaccurate" on stderr; the status says it (inaccurate)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            problem.solve(warm_start=True, **options)
    except cp.error.SolverError as exc:
        raise SolverFailure(what, SolveStatus.ERROR, str(exc).splitlines()[0]) from exc
    except ValueError as exc:  # cvxpy refuses data with NaN or inf before any solver runs
        raise SolverFailure(what, SolveStatus.ERROR, str(exc).splitlines()[0]) from exc
    status = _STATUS.get(problem.status, SolveStatus.ERROR)
    if status is not SolveStatus.OPTIMAL:
        raise SolverFailure(what, status)
