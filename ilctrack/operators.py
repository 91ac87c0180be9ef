"""The lifted model G of paper eq. 17 as an operator.

Laws use ``G.matvec`` (G u), ``G.rmatvec`` (G^T v) and ``G.solve`` (the minimum-norm
solution of G du = e; G^{-1} e when G is square), on lifted vectors as in
:mod:`ilctrack.signals`, following scipy's ``LinearOperator`` conventions. Today there is
one implementation, :class:`DenseLifted`, which forms the matrix; the size it can afford
is its own business (:meth:`DenseLifted.check_size`), not validation's.
"""

from __future__ import annotations

import math
from functools import cached_property

import numpy as np
import scipy.linalg

from ilctrack.models import DiscreteStateSpace

# Rows or columns of a dense lifted G (N noutputs x N ninputs): 4000 is 128 MB.
MAX_LIFTED = 4_000


class DenseLifted:
    """G as a dense ``(N noutputs, N ninputs)`` matrix, with its factorisation made once."""

    def __init__(self, model: DiscreteStateSpace, N: int) -> None:
        self.check_size(N, model.ninputs, model.noutputs)
        self.N = N
        self.ninputs, self.noutputs = model.ninputs, model.noutputs
        self.matrix = model.lifted(N)
        self.shape = self.matrix.shape

    @staticmethod
    def check_size(N: int, ninputs: int, noutputs: int, law: str = "this law") -> None:
        """ValueError naming ``duration`` when a dense G would not fit."""
        if N * max(ninputs, noutputs) > MAX_LIFTED:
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
        how, factor = self._factor
        if how == "lu":
            return scipy.linalg.lu_solve(factor, e, check_finite=False)
        Q, R = factor
        return Q @ scipy.linalg.solve_triangular(R, e, trans="T", check_finite=False)
