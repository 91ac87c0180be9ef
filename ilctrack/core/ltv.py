"""Linear time-varying models and their lifted operator G (the LTV form of paper eq. 17).

An :class:`LTVModel` over a trial of ``N`` samples is::

    x_{t+1} = A_t x_t + B_t u_t,    y[t] = C_t x_{t+1},    t = 0 ... N-1

``A`` ``(N, nstates, nstates)``, ``B`` ``(N, nstates, ninputs)``, ``C`` ``(N, noutputs,
nstates)``: the linearisation of a nonlinear model along a trajectory
(:meth:`ilctrack.core.nonlinear.DiscreteOde.linearise`), ``C_t`` taken at the state
``x_{t+1}`` that ``y[t]`` measures (:mod:`ilctrack.core.signals`). Its lifted map, from
``x_0 = 0``, is ``lift(y) = G lift(u)`` with blocks (row ``i``, column ``j``)::

    G_ij = C_i A_i A_{i-1} ... A_{j+1} B_j   (i >= j),   0   (i < j)

the time-varying generalisation of ``C A^{i-j} B``; for constant matrices it is eq. 17.

:class:`SimulatedLTVLifted` applies G without forming it, with the interface of
:class:`ilctrack.core.operators.SimulatedLifted`:

* ``matvec``: the LTV recursion from zero;
* ``rmatvec``: the adjoint recursion backwards in time, ``s_{N-1} = C_{N-1}^T v_{N-1}``,
  ``s_j = C_j^T v_j + A_{j+1}^T s_{j+1}``, ``(G^T v)_j = B_j^T s_j``;
* ``solve``: the inverse LTV system, which needs every ``D_t = C_t B_t`` invertible
  (``y[t] = C_t A_t x_t + D_t u_t``): ``u_t = D_t^{-1} (e_t - C_t A_t x_t)``, ``x_{t+1} =
  A_t x_t + B_t u_t``; a singular ``D_t`` is refused with a ValueError naming ``t``;
* ``normal_solve``: conjugate gradients on these.

:class:`DenseLTVLifted` forms the matrix (up to ``MAX_LIFTED`` rows or columns) and
inherits the factorisations of :class:`~ilctrack.core.operators.DenseLifted`.
:func:`ltv_lifted_operator` picks one like :func:`~ilctrack.core.operators.lifted_operator`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np

from ilctrack.core.operators import DenseLifted, MatrixFreeLifted
from ilctrack.core.solve import SolverFailure, SolveStatus

# |D_t^{-1}| |D_t| above this: the inverse LTV system is refused as singular at t
MAX_MARKOV_CONDITION = 1e12


@dataclass(frozen=True, eq=False)
class LTVModel:
    """The LTV model of the module docstring, and (when it is a linearisation) the
    ``states`` ``(N + 1, nstates)`` and ``outputs`` ``(N, noutputs)`` it was taken along."""

    A: np.ndarray  # (N, nstates, nstates)
    B: np.ndarray  # (N, nstates, ninputs)
    C: np.ndarray  # (N, noutputs, nstates)
    states: np.ndarray | None = None
    outputs: np.ndarray | None = None

    @property
    def N(self) -> int:
        return self.A.shape[0]

    @property
    def nstates(self) -> int:
        return self.A.shape[1]

    @property
    def ninputs(self) -> int:
        return self.B.shape[2]

    @property
    def noutputs(self) -> int:
        return self.C.shape[1]

    def simulate_from_zero(self, u: np.ndarray) -> np.ndarray:
        """``y`` ``(N, noutputs)`` of the LTV system from ``x_0 = 0`` under ``u``."""
        x = np.zeros(self.nstates)
        y = np.empty((self.N, self.noutputs))
        A, B, C = self.A, self.B, self.C
        for t in range(self.N):
            x = A[t] @ x + B[t] @ u[t]
            y[t] = C[t] @ x
        return y

    def lifted(self) -> np.ndarray:
        """The dense ``(N noutputs, N ninputs)`` G of the module docstring: all columns
        at once, one batched product per lag (``N`` products, not ``N^2 / 2``)."""
        N, m, p = self.N, self.ninputs, self.noutputs
        blocks = np.zeros((N, N, p, m))
        # P[j] = A_{j+L} ... A_{j+1} B_j for lag L, columns j = 0 ... N-1-L
        P = self.B.copy()
        for lag in range(N):
            rows = np.arange(lag, N)
            cols = rows - lag
            if lag > 0:
                P = np.matmul(self.A[rows], P[: N - lag])
            blocks[rows, cols] = np.matmul(self.C[rows], P)
        return blocks.transpose(0, 2, 1, 3).reshape(N * p, N * m)

    def markov_check(self) -> None:
        """ValueError unless every ``D_t = C_t B_t`` is square and invertible (the
        inverse LTV system exists)."""
        if self.ninputs != self.noutputs:
            raise ValueError(
                f"controller.kind: the inverse of the linearised G_nominal needs ninputs = "
                f"noutputs, got {self.ninputs} and {self.noutputs}"
            )
        D = np.matmul(self.C, self.B)
        with np.errstate(all="ignore"):
            condition = np.linalg.cond(D)
        bad = np.flatnonzero(~(condition < MAX_MARKOV_CONDITION))
        if bad.size:
            t = int(bad[0])
            raise ValueError(
                f"nominal: the linearised model's first Markov parameter C_t B_t is singular "
                f"at sample t = {t} (condition {condition[t]:.3g}) along the trajectory, so "
                "G_nominal has no inverse there (an output that the input does not reach "
                "within one sample)"
            )


def invertible(model: LTVModel) -> None:
    """:meth:`LTVModel.markov_check` at run time: a SolverFailure (a status of the run,
    with the trials so far), not a ValueError (a refused config)."""
    try:
        model.markov_check()
    except ValueError as exc:
        raise SolverFailure("G_nominal^-1", SolveStatus.ERROR, str(exc)) from None


class SimulatedLTVLifted(MatrixFreeLifted):
    """G of the module docstring by LTV recursions, never formed: memory O(N n^2)."""

    def __init__(self, model: LTVModel) -> None:
        self.check_size(model.N, model.ninputs, model.noutputs)
        self.model = model
        self.N = model.N
        self.ninputs, self.noutputs = model.ninputs, model.noutputs
        self.shape = (self.N * self.noutputs, self.N * self.ninputs)

    def matvec(self, u: np.ndarray) -> np.ndarray:
        """G u: the LTV system's output from x = 0 under ``u``."""
        return self.model.simulate_from_zero(u.reshape(self.N, self.ninputs)).reshape(-1)

    def rmatvec(self, v: np.ndarray) -> np.ndarray:
        """G^T v by the adjoint recursion backwards in time (module docstring)."""
        A, B, C = self.model.A, self.model.B, self.model.C
        v = v.reshape(self.N, self.noutputs)
        out = np.empty((self.N, self.ninputs))
        s = np.zeros(self.model.nstates)
        for j in range(self.N - 1, -1, -1):
            s = C[j].T @ v[j] + (A[j + 1].T @ s if j + 1 < self.N else 0.0)
            out[j] = B[j].T @ s
        return out.reshape(-1)

    @cached_property
    def _inverse(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(D_t^-1, C_t A_t, (A_t - B_t D_t^-1 C_t A_t)^T, B_t D_t^-1)`` for every t,
        each ``(N, ., .)``: the inverse LTV system's matrices (:meth:`solve`; the closed
        loop's transposed, as :func:`_affine_recursion` reads them)."""
        invertible(self.model)
        A, B, C = self.model.A, self.model.B, self.model.C
        Dinv = np.linalg.inv(np.matmul(C, B))
        CA = np.matmul(C, A)
        gain = np.matmul(B, Dinv)
        closed = A - np.matmul(gain, CA)
        return Dinv, CA, np.ascontiguousarray(closed.transpose(0, 2, 1)), gain

    def solve(self, e: np.ndarray) -> np.ndarray:
        """G^{-1} e by the inverse LTV system from x = 0 (module docstring):
        ``u_t = D_t^-1 (e_t - C_t A_t x_t)``, ``x_{t+1} = A_t x_t + B_t u_t``, that is
        ``x_{t+1} = (A_t - B_t D_t^-1 C_t A_t) x_t + B_t D_t^-1 e_t``: the state recursion
        is the only sequential part (one CasADi ``mapaccum`` call, :func:`_affine_recursion`:
        speed, ~10x a numpy loop at N = 1000), the inputs follow from the states at once."""
        Dinv, CA, closed_T, gain = self._inverse
        e = e.reshape(self.N, self.noutputs)
        drive = np.einsum("tij,tj->ti", gain, e)
        n = self.model.nstates
        x = np.zeros((self.N, n))  # x_0 ... x_{N-1}
        if self.N > 1:
            from ilctrack.core.casadi_eval import evaluate_into

            recursion = _affine_recursion(n, self.N - 1)
            evaluate_into(recursion, [np.zeros(n), closed_T[:-1], drive[:-1]], [x[1:]])
        u = np.einsum("tij,tj->ti", Dinv, e - np.einsum("tij,tj->ti", CA, x))
        return u.reshape(-1)


@lru_cache(maxsize=16)
def _affine_recursion(nstates: int, steps: int):
    """``x_{t+1} = M_t x_t + d_t`` for t = 0 ... steps - 1 as one ``mapaccum``: inputs
    ``x_0`` ``(nstates,)``, the ``M_t`` (each column-major, ``(nstates^2, steps)``) and the
    ``d_t`` ``(nstates, steps)``; output ``x_1 ... x_steps`` ``(nstates, steps)``. CasADi is
    imported here: an LTI config's validation never needs it."""
    import casadi as ca

    x = ca.SX.sym("x", nstates)
    M = ca.SX.sym("M", nstates, nstates)
    d = ca.SX.sym("d", nstates)
    step = ca.Function("affine_step", [x, ca.vec(M), d], [M @ x + d])
    return step.mapaccum(steps)


class DenseLTVLifted(DenseLifted):
    """G of the module docstring as a dense matrix, with DenseLifted's factorisations.
    A square G is refused for ``solve`` when a ``D_t`` is singular (G is then singular:
    it is block lower triangular with the D_t on its diagonal)."""

    def __init__(self, model: LTVModel) -> None:
        self.check_dense(model.N, model.ninputs, model.noutputs)
        self.model = model
        self.N = model.N
        self.ninputs, self.noutputs = model.ninputs, model.noutputs
        self.matrix = model.lifted()
        self.shape = self.matrix.shape

    def solve(self, e: np.ndarray) -> np.ndarray:
        if self.ninputs == self.noutputs:
            invertible(self.model)
        return super().solve(e)


def ltv_lifted_operator(
    model: LTVModel, representation: str = "auto"
) -> DenseLTVLifted | SimulatedLTVLifted:
    """G of ``model``: dense when ``representation`` is ``lifted``, or ``auto`` and it fits
    (``MAX_LIFTED``); simulated otherwise."""
    if representation == "lifted" or (
        representation == "auto" and DenseLifted.fits(model.N, model.ninputs, model.noutputs)
    ):
        return DenseLTVLifted(model)
    return SimulatedLTVLifted(model)
