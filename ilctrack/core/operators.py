"""The lifted model G of paper eq. 17 as an operator.

Laws use ``G.matvec`` (G u), ``G.rmatvec`` (G^T v), ``G.solve`` (the minimum-norm
solution of G du = e; G^{-1} e when G is square) and ``G.normal_solve`` ((q G^T G + r I)^{-1}
v, the norm-optimal / Tikhonov step), on lifted vectors as in :mod:`ilctrack.core.signals`,
following scipy's ``LinearOperator`` conventions. Two implementations sit behind this seam:

* :class:`DenseLifted` forms the ``(N p, N m)`` matrix of eq. 17 and factors it once; up
  to ``MAX_LIFTED`` rows or columns (4000: 128 MB).
* :class:`SimulatedLifted` never forms G: ``G u`` is a simulation of the model from x = 0
  (:func:`ilctrack.core.models.propagate`, in blocks), ``G^T v`` the time-reversed simulation
  of the adjoint system ``(A^T, C^T, B^T)`` on the time-reversed ``v``, ``G^{-1} e`` a
  simulation of the inverse system (it needs ``D = C B_d`` invertible), and
  ``normal_solve`` conjugate gradients on these. Memory O(N (n + m + p)).

:func:`lifted_operator` picks one: as the config's ``nominal.representation`` says, or for
``auto`` by what the law does with G, dense up to a measured size (``AUTO_DENSE_ROWS``).
Whatever fits both agrees to rounding (a test holds them to 1e-9 relative).

The seam for laws that minimise ``q |e - G du|^2 + r |du|^2`` (norm-optimal ILC) or step
along ``G^T e`` (gradient ILC): call ``G.rmatvec(e)`` for the gradient direction,
``G.matvec(d)`` for its effect on the error (exact line search: ``alpha = |G^T e|^2 /
|G G^T e|^2``), and ``G.normal_solve(q * G.rmatvec(e), q=q, r=r)`` for the norm-optimal
``du``; each works unchanged for 100 and for 100,000 samples.
"""

from __future__ import annotations

import math
from functools import cached_property

import numpy as np

from ilctrack.core.models import DiscreteStateSpace, propagate
from ilctrack.core.solve import SolverFailure, SolveStatus

# Rows or columns of a dense lifted G (N noutputs x N ninputs): 4000 is 128 MB.
MAX_LIFTED = 4_000
# Entries of one lifted vector (N max(ninputs, noutputs)) the simulated operator takes:
# 10^7 is 80 MB per vector, and a law keeps a handful.
MAX_OPERATOR = 10_000_000


class LiftedOperator:
    """A lifted G with scipy's ``LinearOperator`` conventions, not its class: a subclass sets
    ``shape``, ``N``, ``ninputs``, ``noutputs`` and defines ``matvec(u)`` (G u) and
    ``rmatvec(v)`` (G^T v) on lifted vectors (:mod:`ilctrack.core.signals`). ``G @ u``,
    ``G @ X`` and ``G.T`` work as on a ``LinearOperator``; :meth:`as_linear_operator` is the
    :class:`scipy.sparse.linalg.LinearOperator` itself, for ``svds`` and scipy's iterative
    solvers (which also take ``G`` as it is: ``aslinearoperator`` wraps any object with
    ``shape`` and ``matvec``). Not a subclass so that importing the laws, and so checking a
    config, imports no scipy.sparse (0.3 s; issue 21)."""

    dtype = np.dtype(float)

    def as_linear_operator(self):
        """This G as a :class:`scipy.sparse.linalg.LinearOperator` (its ``matvec``,
        ``rmatvec`` on flattened vectors; matrices column by column)."""
        import scipy.sparse.linalg as spla

        return spla.LinearOperator(
            self.shape,
            matvec=lambda u: self.matvec(np.ravel(u)),
            rmatvec=lambda v: self.rmatvec(np.ravel(v)),
            matmat=lambda X: np.column_stack([self.matvec(np.ravel(x)) for x in X.T]),
            rmatmat=lambda X: np.column_stack([self.rmatvec(np.ravel(x)) for x in X.T]),
            dtype=self.dtype,
        )

    def __matmul__(self, x):
        """``G @ u`` (a lifted vector) or ``G @ X`` (columns), as ``LinearOperator.dot``."""
        return self.as_linear_operator() @ x

    @property
    def T(self):
        """G^T as a :class:`scipy.sparse.linalg.LinearOperator`."""
        return self.as_linear_operator().T

    def condition_estimate(self) -> float | None:
        """An estimate of G's condition number where it comes cheaply (the dense G's
        factors); None where it does not (a simulated G checks its inverse system's
        growth instead)."""
        return None


class DenseLifted(LiftedOperator):
    """G as a dense ``(N noutputs, N ninputs)`` matrix, with its factorisation made once."""

    def __init__(self, model: DiscreteStateSpace, N: int) -> None:
        self.check_dense(N, model.ninputs, model.noutputs)
        self.N = N
        self.ninputs, self.noutputs = model.ninputs, model.noutputs
        self.matrix = model.lifted(N)
        self.shape = self.matrix.shape

    @staticmethod
    def fits(N: int, ninputs: int, noutputs: int) -> bool:
        return N * max(ninputs, noutputs) <= MAX_LIFTED

    @staticmethod
    def check_size(N: int, ninputs: int, noutputs: int, law: str = "this law") -> None:
        """ValueError naming ``duration`` when G does not fit as an operator at all.
        (:func:`ilctrack.core.numerics.check_invertible_lifted` calls it: above MAX_LIFTED the
        simulated operator takes over, so only MAX_OPERATOR refuses.)"""
        if N * max(ninputs, noutputs) > MAX_OPERATOR:
            raise ValueError(
                f"duration: {law} works on the lifted G_nominal, vectors of N max(ninputs, "
                f"noutputs) = {N * max(ninputs, noutputs)} entries for N = {N}; at most "
                f"{MAX_OPERATOR}: shorten duration or lengthen dt"
            )

    @staticmethod
    def check_dense(N: int, ninputs: int, noutputs: int, law: str = "this law") -> None:
        """ValueError naming ``duration`` when a dense G would not fit."""
        if not DenseLifted.fits(N, ninputs, noutputs):
            raise ValueError(
                f"duration: {law} builds the lifted G_nominal, (N noutputs) x (N ninputs) = "
                f"{N * noutputs}x{N * ninputs} for N = {N}; at most {MAX_LIFTED} rows and "
                "columns: shorten duration or lengthen dt"
            )

    def matvec(self, u: np.ndarray) -> np.ndarray:
        return self.matrix @ u

    def rmatvec(self, v: np.ndarray) -> np.ndarray:
        return self.matrix.T @ v

    @cached_property
    def _factor(self):
        import scipy.linalg

        G = self.matrix
        if G.shape[0] == G.shape[1]:
            return "lu", scipy.linalg.lu_factor(G, check_finite=False)
        # wide G (more inputs than outputs): du = Q R^{-T} e from G^T = Q R, the minimum-norm
        # solution of G du = e
        Q, R = np.linalg.qr(G.T)
        return "qr", (Q, R)

    def condition_estimate(self) -> float:
        """An estimate of the 1-norm condition number of G (square: LAPACK's gecon on the
        LU factors; wide: trcon on R of G^T = Q R), O(n^2) once the factors exist; inf
        when G is singular to working precision."""
        import scipy.linalg.lapack

        how, factor = self._factor
        with np.errstate(all="ignore"):
            if how == "lu":
                lu, _ = factor
                anorm = float(np.abs(self.matrix).sum(axis=0).max())
                rcond, _ = scipy.linalg.lapack.dgecon(lu, anorm, norm="1")
            else:
                rcond, _ = scipy.linalg.lapack.dtrcon(factor[1], norm="1")
        return math.inf if not rcond > 0 else 1.0 / float(rcond)

    def solve(self, e: np.ndarray) -> np.ndarray:
        """The minimum-norm du with G du = e (G^{-1} e for a square G), from a
        factorisation made on the first call."""
        import scipy.linalg

        how, factor = self._factor
        if how == "lu":
            return scipy.linalg.lu_solve(factor, e, check_finite=False)
        Q, R = factor
        return Q @ scipy.linalg.solve_triangular(R, e, trans="T", check_finite=False)

    def normal_solve(self, v: np.ndarray, *, q: float = 1.0, r: float = 0.0) -> np.ndarray:
        """``(q G^T G + r I)^{-1} v`` by a Cholesky factorisation (made on every call)."""
        import scipy.linalg

        G = self.matrix
        W = q * (G.T @ G) + r * np.eye(G.shape[1])
        try:
            return scipy.linalg.cho_solve(scipy.linalg.cho_factor(W), v, check_finite=False)
        except np.linalg.LinAlgError as exc:
            raise SolverFailure("normal equations", SolveStatus.ERROR, str(exc)) from exc


class MatrixFreeLifted(LiftedOperator):
    """What a G that is never formed shares, LTI (:class:`SimulatedLifted`) or LTV
    (:class:`ilctrack.core.ltv.SimulatedLTVLifted`): the size check, the refusal of
    ``matrix``, and the normal equations solved by conjugate gradients on ``matvec`` and
    ``rmatvec``."""

    check_size = staticmethod(DenseLifted.check_size)

    @property
    def matrix(self) -> np.ndarray:
        raise ValueError(
            f"duration: the lifted G_nominal is not formed for N = {self.N} (representation "
            "operator); this needs the dense matrix: shorten duration or lengthen dt"
        )

    def normal_solve(
        self,
        v: np.ndarray,
        *,
        q: float = 1.0,
        r: float = 0.0,
        rtol: float = 1e-10,
        maxiter: int = 1000,
    ) -> np.ndarray:
        """``(q G^T G + r I)^{-1} v`` by conjugate gradients (two simulations per
        iteration); SolverFailure (inaccurate) when ``rtol`` is not reached in ``maxiter``
        iterations. The iterations grow like sqrt(cond) = sqrt(1 + q sigma_max^2 / r)."""
        import scipy.sparse.linalg as spla

        n = self.shape[1]
        op = spla.LinearOperator(
            (n, n), matvec=lambda x: q * self.rmatvec(self.matvec(x)) + r * x, dtype=float
        )
        x, info = spla.cg(op, v, rtol=rtol, atol=0.0, maxiter=maxiter)
        if info != 0:
            raise SolverFailure(
                "normal equations (CG)", SolveStatus.INACCURATE, f"no convergence in {maxiter}"
            )
        return x


class SimulatedLifted(MatrixFreeLifted):
    """G of eq. 17 as simulations of the model (see the module docstring); never formed.

    ``solve`` needs G square with an invertible first Markov parameter ``D = C B_d``: then
    ``e_k = C A x_k + D u_k`` gives the inverse system ``u_k = D^{-1} (e_k - C A x_k)``,
    ``x_{k+1} = (A - B D^{-1} C A) x_k + B D^{-1} e_k``. Its poles are the zeros of the
    model: a zero outside the unit circle makes the inverse (and cond(G)) grow like
    ``inverse_growth ** N``, and :meth:`solve` is then refused with that figure.
    """

    def __init__(self, model: DiscreteStateSpace, N: int) -> None:
        self.check_size(N, model.ninputs, model.noutputs)
        self.N = N
        self.model = model
        self.ninputs, self.noutputs = model.ninputs, model.noutputs
        self.shape = (N * model.noutputs, N * model.ninputs)

    def matvec(self, u: np.ndarray) -> np.ndarray:
        """G u: the model's output from x = 0 under ``u``."""
        model = self.model
        x = propagate(model.A, model.B, u.reshape(self.N, self.ninputs), np.zeros(model.nstates))
        return (x[1:] @ model.C.T).reshape(-1)

    def rmatvec(self, v: np.ndarray) -> np.ndarray:
        """G^T v = tau G_adj tau v: (G^T v)_j = B^T sum_{i >= j} (A^T)^{i-j} C^T v_i, the
        adjoint system run backwards in time."""
        model = self.model
        w = v.reshape(self.N, self.noutputs)[::-1]
        s = propagate(model.A.T, model.C.T, w, np.zeros(model.nstates))
        return (s[1:] @ model.B)[::-1].reshape(-1)

    @cached_property
    def _inverse(self):
        model = self.model
        if self.ninputs != self.noutputs:
            raise ValueError(
                f"controller.kind: G_nominal^{{-1}} by the inverse system needs ninputs = "
                f"noutputs, got {self.ninputs} and {self.noutputs} (representation operator)"
            )
        D = model.C @ model.B
        try:
            Dinv = np.linalg.inv(D)
        except np.linalg.LinAlgError:
            raise ValueError(
                "nominal.B: the first Markov parameter C B_d is singular, so G_nominal has no "
                "inverse and the inverse system does not exist"
            ) from None
        CA = model.C @ model.A
        Ai = model.A - model.B @ Dinv @ CA
        return Ai, model.B @ Dinv, -Dinv @ CA, Dinv

    @cached_property
    def inverse_growth(self) -> float:
        """Spectral radius of the inverse system (the largest |zero| of the model)."""
        Ai = self._inverse[0]
        return float(np.max(np.abs(np.linalg.eigvals(Ai)))) if Ai.size else 0.0

    def _growth_check(self) -> None:
        log_growth = self.N * np.log(max(self.inverse_growth, 1.0))
        if not log_growth < np.log(1e8):
            raise SolverFailure(
                "G_nominal^-1",
                SolveStatus.ERROR,
                f"the inverse system grows by {self.inverse_growth:.6g}^N = "
                f"1e{log_growth / np.log(10):.0f} over the trial (a zero of the model outside "
                "the unit circle): not computable",
            )

    def solve(self, e: np.ndarray) -> np.ndarray:
        """G^{-1} e by simulating the inverse system from x = 0."""
        Ai, Bi, Ci, Di = self._inverse
        self._growth_check()
        e = e.reshape(self.N, self.noutputs)
        x = propagate(Ai, Bi, e, np.zeros(Ai.shape[0]))
        return (x[:-1] @ Ci.T + e @ Di.T).reshape(-1)

    def solve_transpose(self, w: np.ndarray) -> np.ndarray:
        """G^{-T} w: the inverse system's lifted matrix transposed, run backwards in time
        (its blocks are D^{-1} on the diagonal and C_i A_i^j B_i below)."""
        Ai, Bi, Ci, Di = self._inverse
        self._growth_check()
        w = w.reshape(self.N, self.noutputs)[::-1]
        s = propagate(Ai.T, Ci.T, w, np.zeros(Ai.shape[0]))
        return (s[:-1] @ Bi + w @ Di)[::-1].reshape(-1)


# representation: auto, by what a law does with G: the dense G while N max(ninputs,
# noutputs) is at most this many rows, the simulated one above. Measured on this 2-core
# machine (benchmarks/bench.py, `representation`: the law built on a fresh problem plus 10
# updates, dense against simulated, interleaved, the paper's plant: rows = 2 N):
#   solve   (G^{-1} e, ilc_qp): LU once, O(N^3), and lu_solve, O(N^2), against the inverse
#           system, O(N); at N = 200 dense 50 ms against 75 ms, at N = 250 67 ms against
#           19 ms (above 256 samples the simulation runs in blocks, models.SHORT);
#   normal  ((G^T Q G + R)^{-1} G^T Q e, ilc_norm_optimal): the dense Cholesky, O(N^3)
#           once, against the Riccati sweep, O(N) an update; N = 300: 83 against 111 ms,
#           N = 400: 181 against 150 ms;
#   adjoint (G u, G^T v and sigma_max by ARPACK, ilc_gradient): dense products, O(N^2),
#           against simulations, O(N), ARPACK's dozens of them once; N = 500: 73 against
#           88 ms, N = 600: 116 against 102 ms;
#   default (the contraction criterion; ilc_lqr and ilc_constrained, which need the matrix
#           anyway; mpc_ilc's closed loop, whose learning law then chooses for itself):
#           dense while it fits, as before.
# The paper's N = 100 (200 rows) stays dense for every use: its numbers are bit for bit.
AUTO_DENSE_ROWS = {"solve": 400, "normal": 600, "adjoint": 1000, "default": MAX_LIFTED}


def prefers_dense(
    representation: str, N: int, ninputs: int, noutputs: int, use: str = "default"
) -> bool:
    """Whether G is held dense for ``use`` (a key of ``AUTO_DENSE_ROWS``): always for
    ``lifted``, never for ``operator``; for ``auto`` while it fits and N max(ninputs,
    noutputs) is within ``AUTO_DENSE_ROWS[use]``. A ``solve`` on a non-square G stays
    dense while it fits (the inverse system needs ninputs = noutputs)."""
    if representation != "auto":
        return representation == "lifted"
    if not DenseLifted.fits(N, ninputs, noutputs):
        return False
    if use == "solve" and ninputs != noutputs:
        return True
    return N * max(ninputs, noutputs) <= AUTO_DENSE_ROWS[use]


def lifted_operator(
    model: DiscreteStateSpace, N: int, representation: str = "auto", use: str = "default"
) -> DenseLifted | SimulatedLifted:
    """G_nominal of eq. 17: dense when :func:`prefers_dense` says so for ``use``;
    simulated otherwise."""
    if prefers_dense(representation, N, model.ninputs, model.noutputs, use):
        return DenseLifted(model, N)
    return SimulatedLifted(model, N)
