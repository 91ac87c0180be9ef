"""The condensed MPC quadratic program (paper eq. 19-22 with the states eliminated).

Over a horizon of ``H`` steps the predicted outputs of the nominal model are, lifted as in
:mod:`ilctrack.core.signals`,

    Y = Psi x + Gamma U,   Psi = [C A; C A^2; ...; C A^H],   Gamma = lifted G of H steps

so the MPC cost of eq. 21-22, ``|r - Y|_Qbar^2 + |U|_Rbar^2`` (Qbar, Rbar block diagonal),
is ``U^T W U - 2 g^T U + const`` with the constant Hessian ``W = Gamma^T Qbar Gamma + Rbar``
and ``g = Gamma^T Qbar (r - Psi x)``: only ``g`` moves with the state and the reference.
:class:`CondensedQP` builds ``W`` once, factors it (Cholesky), and solves every step

    min_U  1/2 U^T W U - g^T U   s.t.  u_min <= U <= u_max

An optional input target (offset-free MPC's steady-state input, linear in the reference
and the state: ``U_s = S_r r + S_x x``) makes the input cost ``|U - U_s|_Rbar^2``; it only
adds ``Rbar U_s`` to ``g``, so ``g = F_r r - F_x x`` with constant ``F_r``, ``F_x`` either way.

with a fast exit: the unconstrained minimiser ``W^{-1} g = K_r r - K_x x`` (two small
matrix-vector products) is the answer whenever it lies inside the bounds. Otherwise DAQP
(a dual active-set solver for dense QPs, set up once and updated with the new ``g``; it
keeps its working set between calls, a warm start) solves it. An active-set solution is
exact up to rounding once its active set is right, so it matches an interior-point
solution (cvxpy's Clarabel at 1e-10) to far better than 1e-6. DAQP was chosen by
measurement on the paper's MPC (H = 20, 40 variables): ``benchmarks/bench.py`` records the
per-step times of daqp, proxsuite and OSQP called directly.
"""

from __future__ import annotations

import numpy as np

from ilctrack.core.models import DiscreteStateSpace
from ilctrack.core.solve import SolverFailure, SolveStatus

# DAQP exit flags (daqp/include/constants.h): > 0 solved; the rest mapped to one status set.
_DAQP_STATUS = {
    -1: SolveStatus.INFEASIBLE,
    -2: SolveStatus.ERROR,  # cycling
    -3: SolveStatus.UNBOUNDED,
    -4: SolveStatus.INACCURATE,  # iteration limit
    -5: SolveStatus.ERROR,  # non-convex
    -6: SolveStatus.ERROR,  # overdetermined initial working set
}


# the reductions without ndarray.min's Python wrapper (a microsecond a step)
_min, _max = np.minimum.reduce, np.maximum.reduce


def prediction_matrices(model: DiscreteStateSpace, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """``Psi`` ``(H p, n)`` and ``Gamma`` ``(H p, H m)`` with ``Y = Psi x + Gamma U``."""
    n = model.nstates
    Psi = np.empty((horizon, model.noutputs, n))
    Ak = np.eye(n)
    for j in range(horizon):
        Ak = model.A @ Ak
        Psi[j] = model.C @ Ak
    return Psi.reshape(horizon * model.noutputs, n), model.lifted(horizon)


class CondensedQP:
    """The MPC QP of one configuration, built and factored once (see the module docstring).

    :meth:`solve` takes the state ``x`` ``(n,)`` and the terms of a lifted reference window
    (:meth:`reference_terms`) and returns the whole optimal input sequence ``U``
    ``(H m,)``.
    """

    def __init__(
        self,
        model: DiscreteStateSpace,
        horizon: int,
        Q: np.ndarray,
        R: np.ndarray,
        input_limits: tuple[float, float] | None,
        input_target: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        import scipy.linalg

        Psi, Gamma = prediction_matrices(model, horizon)
        Qbar = np.kron(np.eye(horizon), Q)
        Rbar = np.kron(np.eye(horizon), R)
        F = Gamma.T @ Qbar
        W = Gamma.T @ Qbar @ Gamma + Rbar
        self.hessian = (W + W.T) / 2
        self._F, self._FPsi = F, F @ Psi  # g = F r - F Psi x
        if input_target is not None:  # U_s = S_r r + S_x x adds Rbar U_s to g
            S_r, S_x = input_target
            self._F, self._FPsi = F + Rbar @ S_r, F @ Psi - Rbar @ S_x
        try:
            factor = scipy.linalg.cho_factor(self.hessian)
        except (np.linalg.LinAlgError, ValueError) as exc:  # not PD, or overflowed to inf
            detail = f"the Hessian cannot be factored: {str(exc).splitlines()[0]}"
            raise SolverFailure("MPC condensed QP", SolveStatus.ERROR, detail) from exc
        self._Kr = scipy.linalg.cho_solve(factor, self._F)
        if input_target is None:
            self._Kx = self._Kr @ Psi  # (the rounding the paper's numbers were made with)
        else:
            self._Kx = scipy.linalg.cho_solve(factor, self._FPsi)
        self.size = horizon * model.ninputs
        self.limits = input_limits
        self.active_set_solves = 0  # steps that needed the QP solver (bounds active)
        self._daqp = None
        if input_limits is not None:
            self._lo, self._hi = float(input_limits[0]), float(input_limits[1])
            self._low, self._high = np.full(self.size, self._lo), np.full(self.size, self._hi)

    def _solver(self):
        if self._daqp is None:
            import daqp

            self._daqp = daqp.Model()
            empty = np.zeros((0, self.size))
            self._daqp.setup(self.hessian, np.zeros(self.size), empty, self._high, self._low)
            # feasibility to 1e-10 (the default 1e-6 would let bounds be overstepped by it)
            self._daqp.settings = {"primal_tol": 1e-10}
        return self._daqp

    def gains(self, ninputs: int) -> tuple[np.ndarray, np.ndarray]:
        """``(K_r, K_x)`` of the first move, ``u_k = K_r r - K_x x`` when no bound is active:
        the MPC as a linear controller (``ilctrack.core.closed_loop``)."""
        return self._Kr[:ninputs], self._Kx[:ninputs]

    def reference_terms(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(K_r r, F r)`` for lifted reference windows ``r`` ``(..., H p)``: the parts of
        the unconstrained minimiser and of ``g`` that do not depend on the state. The
        reference of a trial is known before it starts, so MPC computes them for every
        step at once."""
        return r @ self._Kr.T, r @ self._F.T

    def solve(
        self, x: np.ndarray, terms: tuple[np.ndarray, np.ndarray], what: str = "MPC step"
    ) -> np.ndarray:
        """The optimal ``U`` ``(H m,)`` for the state ``x`` and the reference window whose
        :meth:`reference_terms` are ``terms``."""
        U = terms[0] - self._Kx @ x
        # no bound active: the unconstrained minimiser is the answer (a NaN fails both tests)
        if self.limits is None or (self._lo <= _min(U) and _max(U) <= self._hi):
            return U
        if not np.isfinite(U).all():  # a non-finite state: NaN inputs, the run reports it
            return np.full(self.size, np.nan)
        solver = self._solver()
        solver.update(f=self._FPsi @ x - terms[1])  # f = -g = -(F r - F Psi x)
        U, _, flag, _ = solver.solve()
        self.active_set_solves += 1
        if flag <= 0:
            raise SolverFailure(what, _DAQP_STATUS.get(flag, SolveStatus.ERROR), f"DAQP {flag}")
        return np.asarray(U)


def solve_box_qp(
    W: np.ndarray, g: np.ndarray, limits: tuple[float, float] | None, what: str = "MPC step"
) -> tuple[np.ndarray, bool]:
    """``argmin_U 1/2 U^T W U - g^T U`` s.t. ``lo <= U <= hi`` for a Hessian that changes
    every call (the successive-linearisation MPC, :mod:`ilctrack.core.nonlinear_mpc`):
    the unconstrained minimiser ``W^{-1} g`` (Cholesky) when it lies inside the bounds, else
    DAQP set up on this ``W`` (cold: the Hessian is new). Returns ``(U, used_daqp)``;
    SolverFailure when ``W`` is not positive definite or DAQP fails. The same fast exit and
    solver as :class:`CondensedQP`, which keeps its factor and DAQP model across steps."""
    import scipy.linalg

    W = (W + W.T) / 2
    try:
        L = np.linalg.cholesky(W)
    except np.linalg.LinAlgError as exc:
        detail = "the QP Hessian is not positive definite"
        raise SolverFailure(what, SolveStatus.ERROR, detail) from exc
    U = scipy.linalg.cho_solve((L, True), g, check_finite=False)
    if limits is None:
        return U, False
    lo, hi = float(limits[0]), float(limits[1])
    if lo <= _min(U) and _max(U) <= hi:  # a NaN fails both tests
        return U, False
    if not np.isfinite(U).all():
        return np.full(U.shape, np.nan), False
    import daqp

    size = U.shape[0]
    model = daqp.Model()
    empty = np.zeros((0, size))
    model.setup(W, -np.asarray(g, float), empty, np.full(size, hi), np.full(size, lo))
    model.settings = {"primal_tol": 1e-10}
    U, _, flag, _ = model.solve()
    if flag <= 0:
        raise SolverFailure(what, _DAQP_STATUS.get(flag, SolveStatus.ERROR), f"DAQP {flag}")
    return np.asarray(U), True
