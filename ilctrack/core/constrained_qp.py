"""The QP of constrained ILC, solved without cvxpy: dense through DAQP, or with the states
kept (sparse, banded) through PIQP.

On the nominal model ``x_{t+1} = A x_t + B u_t``, ``y_t = C x_{t+1}`` (the timing of
:mod:`ilctrack.core.signals`), with lifted ``e``, ``u``, ``y`` of the last trial, every
update solves

    min_du  ||e - G du||_Q^2 + ||du||_R^2 + ||u + du||_S^2
    s.t.    lo <= u + du <= hi                                  (input_limits)
            |(u + du)[t+1] - (u + du)[t]| <= rate                (rate_limit, per input)
            y_lo <= y + G du <= y_hi                             (output bounds)

with diagonal ``Q = diag(q^2)``, ``R = diag(r^2)``, ``S = diag(s^2)`` (``q``, ``r``, ``s``
lifted, time-major) and per-sample output bounds ``y_lo``, ``y_hi`` ``(N p,)``, lifted
time-major as ``y`` (:mod:`ilctrack.core.signals`: entry ``t p + j`` bounds output ``j`` at
time ``(t + 1) dt``); constant ``output_limits`` are the case of every ``y_lo`` entry one
number and every ``y_hi`` entry another. Halved and without its constant, the cost is
``1/2 du^T H du + f^T du``,

    H = G^T Q G + R + S,   f = -G^T Q e + S u,

and only ``f`` and the bounds move between trials. Two formulations of the same problem:

* :class:`DenseConstrainedQP`: ``H`` is formed and factored once and the problem handed to
  DAQP (a dual active-set solver: exact once its active set is right; warm-started by the
  last trial's working set, which the law keeps in its state). Memory O((N m)^2), setup
  O((N m)^3).
* :class:`SparseConstrainedQP`: the states stay variables, ``z = [du_0, x_1, du_1, x_2,
  ...]`` with ``x`` the predicted state change: the dynamics are ``N nstates`` equality rows
  ``x_{t+1} - A x_t - B du_t = 0`` (x_0 = 0), the cost is block diagonal
  (``C^T Q_t C`` on ``x_{t+1}``, ``R_t + S_t`` on ``du_t``) and every constraint touches
  one or two neighbouring samples, so the KKT matrix is banded and a Newton step of the
  interior point (PIQP, sparse LDL^T) costs O(N (nstates + ninputs)^3). Memory and time
  linear in N. Set up once, updated with the new ``f`` and bounds each trial.

Both return ``du`` ``(N m,)`` and raise :class:`~ilctrack.core.solve.SolverFailure` with the
shared status set. The cvxpy problem of ``ilctrack.controllers.ilc_constrained`` is their
reference (tests hold them to 1e-6 on random plants, limits and weights).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ilctrack.core.models import DiscreteStateSpace
from ilctrack.core.operators import MAX_LIFTED
from ilctrack.core.qp import _DAQP_STATUS
from ilctrack.core.solve import SolverFailure, SolveStatus

if TYPE_CHECKING:  # scipy.sparse is imported where it is used: checking a config needs none
    import scipy.sparse as sp

# solver "auto": DAQP while N ninputs is at most this, the sparse formulation above. Measured
# on this 2-core machine (benchmarks/bench.py, constrained_ilc "runs": whole 10-update runs
# of the shipped configs at N = 100 ... 500, daqp against sparse, load average 15-20). With
# only the box (configs/constrained.yaml, R = S = 0: a singular cost, which slows the
# interior point) DAQP is faster to N = 500 (0.18 s against 1.6 s at N = 200, 2.7 s against
# 3.4 s at N = 500); with rate or output limits, general rows whose active set DAQP builds
# one row at a time (configs/constrained_rate.yaml), DAQP wins at N = 100 (0.09 s against
# 0.17 s) and the sparse path from N = 200 on (0.31 s against 0.37 s; 0.69 s against 3.3 s
# at N = 500).
DENSE_MAX_INPUTS = {"box": 1000, "general": 200}
# The sparse formulation's size limit, N (nstates + ninputs) variables. Measured: N = 100,000
# on the paper's plant (600,000 variables, rate and output limits) took 0.93 GB peak for the
# whole run and 27 s for one update; this bound is about 1.5 GB.
MAX_SPARSE_VARIABLES = 1_000_000


def formulation(solver: str, N: int, ninputs: int, noutputs: int, general_rows: bool = True) -> str:
    """The solver ``auto`` stands for: ``daqp`` while N ninputs is within
    ``DENSE_MAX_INPUTS`` (``general`` when there are rate or output limits, ``box`` when
    there are only input limits) and the dense G fits, ``sparse`` above. Any other name is
    returned as it is."""
    if solver != "auto":
        return solver
    limit = DENSE_MAX_INPUTS["general" if general_rows else "box"]
    dense = N * ninputs <= limit and N * max(ninputs, noutputs) <= MAX_LIFTED
    return "daqp" if dense else "sparse"


# DAQP's "no bound" (daqp/include/constants.h: DAQP_INF)
_DAQP_INF = 1e30

# PIQP's status names onto the shared set (piqp/include/piqp/typedefs.hpp)
_PIQP_STATUS = {
    "PIQP_SOLVED": SolveStatus.OPTIMAL,
    "PIQP_MAX_ITER_REACHED": SolveStatus.INACCURATE,
    "PIQP_PRIMAL_INFEASIBLE": SolveStatus.INFEASIBLE,
    "PIQP_DUAL_INFEASIBLE": SolveStatus.UNBOUNDED,
    "PIQP_NUMERICS": SolveStatus.ERROR,
    "PIQP_UNSOLVED": SolveStatus.ERROR,
    "PIQP_INVALID_SETTINGS": SolveStatus.ERROR,
}

# Tight tolerances, as cvxpy's solvers are run in ilctrack.core.solve
_PIQP_SETTINGS = {
    "eps_abs": 1e-10,
    "eps_rel": 1e-10,
    "eps_duality_gap_abs": 1e-10,
    "eps_duality_gap_rel": 1e-10,
    "max_iter": 1000,  # a singular cost (R = S = 0) took up to 274 (N = 200, measured)
    "verbose": False,
}


class _Limits:
    """The constraint data shared by both formulations (``N`` samples, ``m`` inputs).

    ``output_bounds`` is None or ``(y_lo, y_hi)``, two lifted vectors ``(N p,)`` (time-major,
    as ``y``) with ``y_lo <= y_hi`` entry by entry, finite."""

    def __init__(self, N, m, input_limits, rate_limit, output_bounds) -> None:
        self.N, self.m = N, m
        self.input_limits = None if input_limits is None else tuple(map(float, input_limits))
        self.rate_limit = None if rate_limit is None or N < 2 else float(rate_limit)
        self.output_bounds = None
        if output_bounds is not None:
            low, high = (np.array(b, dtype=float).reshape(-1) for b in output_bounds)
            if low.shape != high.shape or low.size % N:
                raise ValueError(
                    f"output_bounds: two lifted vectors of N noutputs entries (N = {N}), "
                    f"got {low.size} and {high.size}"
                )
            if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
                raise ValueError("output_bounds: every bound must be finite")
            if np.any(low > high):
                k = int(np.flatnonzero(low > high)[0])
                raise ValueError(
                    f"output_bounds: low > high at entry {k} ({low[k]:g} > {high[k]:g})"
                )
            self.output_bounds = (low, high)

    def rate_of(self, u: np.ndarray) -> np.ndarray:
        """``D u``: ``u[t+1] - u[t]`` for every input, lifted (time-major: entry t m + i)."""
        return u[self.m :] - u[: -self.m]

    def rate_matrix(self) -> sp.csr_matrix:
        """``D`` ``(m (N-1), N m)`` of :meth:`rate_of`."""
        import scipy.sparse as sp

        n = self.N * self.m
        return sp.eye(n - self.m, n, k=self.m, format="csr") - sp.eye(n - self.m, n, format="csr")


class DenseConstrainedQP(_Limits):
    """The QP with ``H`` dense, through DAQP (see the module docstring).

    ``G`` ``(N p, N m)`` is the nominal lifted matrix; ``q``, ``r``, ``s`` are the square
    roots of the lifted diagonal weights, ``(N p,)``, ``(N m,)``, ``(N m,)``.

    DAQP is handed the problem as a least-distance problem: with ``H = L L^T`` (LAPACK's
    Cholesky, once) and ``v = L^T du``, the cost is ``1/2 |v|^2 + (L^{-1} f)^T v`` and every
    constraint row ``k^T du`` becomes ``(L^{-1} k)^T v``. DAQP works on ``L^{-1}`` of its
    Hessian internally, and computes ``A L^{-T}`` with plain loops (34 s for the 4000 rows
    of N = 1000 with rate and output limits, measured); given ``H = I`` it skips that, and
    the product here is one BLAS triangular solve (the whole setup there: 3.2 s).
    """

    def __init__(self, G, q, r, s, *, N, input_limits, rate_limit, output_bounds) -> None:
        import daqp
        import scipy.linalg
        from scipy.linalg.lapack import dtrtrs

        m = G.shape[1] // N
        super().__init__(N, m, input_limits, rate_limit, output_bounds)
        if self.output_bounds is not None and self.output_bounds[0].size != G.shape[0]:
            raise ValueError(
                f"output_bounds: {self.output_bounds[0].size} entries, expected N noutputs = "
                f"{G.shape[0]}"
            )
        self._q2, self._s2 = q * q, s * s
        QG = self._q2[:, None] * G
        H = G.T @ QG
        H[np.diag_indices_from(H)] += r * r + self._s2
        try:
            L = scipy.linalg.cholesky(H, lower=True, check_finite=False)
        except (np.linalg.LinAlgError, ValueError) as exc:  # singular G with R = S = 0
            detail = f"the Hessian G^T Q G + R + S cannot be factored: {str(exc).splitlines()[0]}"
            raise SolverFailure("ILC-constrained QP", SolveStatus.ERROR, detail) from exc
        self._L = L
        self._trtrs = dtrtrs  # LAPACK's triangular solve, for every solve (see solve)
        self._GtQ = QG.T  # f = -G^T Q e + S u
        # the constraint rows K du, as L^{-1} K^T (column j: row j of K L^{-T})
        rows = []
        if self.input_limits is not None:
            rows.append(np.eye(N * m))
        if self.rate_limit is not None:
            rows.append(self.rate_matrix().toarray())
        if self.output_bounds is not None:
            rows.append(G)
        if rows:
            K = np.vstack(rows)
            M = scipy.linalg.solve_triangular(L, K.T, lower=True, check_finite=False).T
        else:
            M = np.zeros((0, N * m))
        size = M.shape[0]
        self._model = daqp.Model()
        # DAQP keeps pointers to its data: keep them alive on self
        self._H, self._M = np.eye(N * m), np.ascontiguousarray(M)
        self._upper, self._lower = np.full(size, _DAQP_INF), np.full(size, -_DAQP_INF)
        self._cold = np.zeros(size, dtype=np.int32)  # DAQP's sense flags: all inactive
        self.working_set = self._cold
        flag, _ = self._model.setup(self._H, np.zeros(N * m), self._M, self._upper, self._lower)
        if flag < 0:
            raise SolverFailure(
                "ILC-constrained QP", _DAQP_STATUS.get(flag, SolveStatus.ERROR), f"DAQP {flag}"
            )
        # feasibility to 1e-10 (DAQP's default 1e-6 would let bounds be overstepped by it);
        # enough iterations to add and drop every constraint a few times
        self._model.settings = {"primal_tol": 1e-10, "iter_limit": max(1000, 10 * size)}

    def solve(self, e, u, y, what: str, working_set=None) -> np.ndarray:
        """``du`` ``(N m,)`` for the lifted error, input and output of the last trial,
        started from ``working_set`` (DAQP's sense flags, one per constraint row; None: cold);
        the optimum's own is left in ``self.working_set`` for the next trial."""
        f = self._s2 * u - self._GtQ @ e
        upper, lower = [], []
        if self.input_limits is not None:
            upper.append(self.input_limits[1] - u)
            lower.append(self.input_limits[0] - u)
        if self.rate_limit is not None:
            rate = self.rate_of(u)
            upper.append(self.rate_limit - rate)
            lower.append(-self.rate_limit - rate)
        if self.output_bounds is not None:
            upper.append(self.output_bounds[1] - y)
            lower.append(self.output_bounds[0] - y)
        # LAPACK's triangular solve called directly (scipy.linalg.solve_triangular's checks
        # cost 0.1 ms each at N m = 200, more than DAQP's solve; measured)
        f_v = self._trtrs(self._L, f, lower=1)[0]
        # The start is the working set handed in (the last trial's, kept in the law's
        # state), never DAQP's memory of its last call: the update is then a function of
        # the trial and the state alone, so a session that restores the law between trials
        # gives the run's numbers (DAQP's own warm start left an ill-conditioned QP, R = S =
        # 0, 1e-8 apart). Cold, every limit active from scratch, the paper's N = 100 QP took
        # 7-14 ms instead of 0.2-0.7 ms (measured).
        sense = self._cold if working_set is None else np.asarray(working_set, dtype=np.int32)
        if upper:
            self._model.update(
                f=f_v, bupper=np.concatenate(upper), blower=np.concatenate(lower), sense=sense
            )
        else:
            self._model.update(f=f_v)
        v, _, flag, info = self._model.solve()
        if flag <= 0:
            raise SolverFailure(what, _DAQP_STATUS.get(flag, SolveStatus.ERROR), f"DAQP {flag}")
        # DAQP's sense flags of the optimum: 1 an active upper bound (lam > 0), 3 = 1 + 2
        # an active lower one (lam < 0), 0 inactive
        lam = np.asarray(info["lam"])
        self.working_set = np.where(lam > 0, 1, np.where(lam < 0, 3, 0)).astype(np.int32)
        return self._trtrs(self._L, np.asarray(v), lower=1, trans=1)[0]  # du = L^{-T} v


class SparseConstrainedQP(_Limits):
    """The QP with the states kept, through PIQP's sparse interior point (see the module
    docstring).

    ``model`` is the nominal discrete model over ``N`` samples; ``q``, ``r``, ``s`` as for
    :class:`DenseConstrainedQP`. The variables ``z`` ``(N (m + n),)`` hold, for sample
    ``t``, ``du_t`` then ``x_{t+1}``; PIQP takes the box on ``u + du`` as bounds on ``z``
    and the rate and output limits as two-sided rows ``h_l <= G_c z <= h_u``, so no row is
    doubled.

    After :meth:`solve`, ``output_change`` ``(N p,)`` is the predicted output change
    ``G du`` of that solve, read off the kept states (``C x_{t+1}``, lifted time-major):
    the law's diagnostic needs no product with the dense G (O((N m)^2), and at N = 1000 a
    multithreaded BLAS call whose worker threads, spinning after it, took the cores from
    the next solve: 66 ms of CPU an update instead of 29, measured)."""

    def __init__(
        self, model: DiscreteStateSpace, q, r, s, *, N, input_limits, rate_limit, output_bounds
    ) -> None:
        import piqp
        import scipy.sparse as sp

        n, m, p = model.nstates, model.ninputs, model.noutputs
        super().__init__(N, m, input_limits, rate_limit, output_bounds)
        if self.output_bounds is not None and self.output_bounds[0].size != N * p:
            raise ValueError(
                f"output_bounds: {self.output_bounds[0].size} entries, expected N noutputs = "
                f"{N * p}"
            )
        w = m + n
        self._w, self._n, self._p = w, n, p
        self._C = np.asarray(model.C, dtype=float)
        self.output_change = np.zeros(N * p)
        self._q2, self._s2 = q * q, s * s
        t = np.arange(N)  # the columns of du_t and of x_{t+1} in z
        self._du_cols = (t[:, None] * w + np.arange(m)).reshape(-1)
        self._x_cols = (t[:, None] * w + m + np.arange(n)).reshape(-1)
        # the cost: R_t + S_t on du_t, C^T Q_t C on x_{t+1}, one (w, w) block per sample
        Qt = self._q2.reshape(N, p)
        P_blocks = np.zeros((N, w, w))
        P_blocks[:, np.arange(m), np.arange(m)] = (r * r + self._s2).reshape(N, m)
        P_blocks[:, m:, m:] = np.einsum("ki,tk,kj->tij", model.C, Qt, model.C)
        self._P = sp.block_diag(list(P_blocks), format="csc")
        self._CtQ = Qt[:, None, :] * model.C.T[None]  # (N, n, p): f on x_{t+1} is -C^T Q_t e_t
        # the dynamics x_{t+1} - A x_t - B du_t = 0 (x_0 = 0), one block row per sample
        row_t = sp.hstack([-sp.csr_matrix(model.B), sp.identity(n)])  # on [du_t, x_{t+1}]
        dynamics = sp.block_diag([row_t] * N, format="csr")
        if N > 1:  # -A x_t sits in the columns of x_t, in the block of sample t - 1
            previous = sp.hstack([sp.csr_matrix((n, m)), -sp.csr_matrix(model.A)])
            dynamics = dynamics + sp.kron(sp.eye(N, N, k=-1), previous)
        rows = []
        if self.rate_limit is not None:
            select_du = sp.csr_matrix(
                (np.ones(N * m), (np.arange(N * m), self._du_cols)), shape=(N * m, N * w)
            )
            rows.append(self.rate_matrix() @ select_du)
        if self.output_bounds is not None:  # y_t = C x_{t+1}
            rows.append(sp.kron(sp.identity(N), sp.hstack([sp.csr_matrix((p, m)), model.C])))
        G_c = sp.vstack(rows, format="csc") if rows else None
        self._solver = piqp.SparseSolver()
        settings = self._solver.settings
        for key, value in _PIQP_SETTINGS.items():
            setattr(settings, key, value)
        self.iterations: list[int] = []  # PIQP's iterations per solve
        c, h_l, h_u, x_l, x_u = self._data(np.zeros(N * p), np.zeros(N * m), np.zeros(N * p))
        self._solver.setup(self._P, c, dynamics.tocsc(), np.zeros(N * n), G_c, h_l, h_u, x_l, x_u)

    def _data(self, e, u, y):
        """The cost vector and the bounds of the trial with lifted ``e``, ``u``, ``y``."""
        N = self.N
        c = np.zeros(N * self._w)
        c[self._du_cols] = self._s2 * u
        c[self._x_cols] = -np.einsum("tnp,tp->tn", self._CtQ, e.reshape(N, self._p)).reshape(-1)
        x_l, x_u = np.full(c.size, -np.inf), np.full(c.size, np.inf)
        if self.input_limits is not None:
            x_l[self._du_cols] = self.input_limits[0] - u
            x_u[self._du_cols] = self.input_limits[1] - u
        low, high = [], []
        if self.rate_limit is not None:
            rate = self.rate_of(u)
            low.append(-self.rate_limit - rate)
            high.append(self.rate_limit - rate)
        if self.output_bounds is not None:
            low.append(self.output_bounds[0] - y)
            high.append(self.output_bounds[1] - y)
        h_l = np.concatenate(low) if low else None
        h_u = np.concatenate(high) if high else None
        return c, h_l, h_u, x_l, x_u

    def solve(self, e, u, y, what: str, working_set=None) -> np.ndarray:
        """``du`` ``(N m,)`` for the lifted error, input and output of the last trial (an
        interior point starts afresh: ``working_set`` is not used)."""
        c, h_l, h_u, x_l, x_u = self._data(e, u, y)
        if h_l is None:
            self._solver.update(c=c, x_l=x_l, x_u=x_u)
        else:
            self._solver.update(c=c, h_l=h_l, h_u=h_u, x_l=x_l, x_u=x_u)
        flag = self._solver.solve()
        self.iterations.append(int(self._solver.result.info.iter))
        status = _PIQP_STATUS.get(flag.name, SolveStatus.ERROR)
        if status is not SolveStatus.OPTIMAL:
            raise SolverFailure(what, status, f"PIQP {flag.name}")
        z = np.asarray(self._solver.result.x)
        states = z[self._x_cols].reshape(self.N, self._n)  # x_{t+1}, t = 0 ... N-1
        self.output_change = (states @ self._C.T).reshape(-1)  # y_t change = C x_{t+1}
        return z[self._du_cols]
