"""MPC on a nonlinear nominal model (``kind: ode``): successive linearisation, and the NLP.

The problem is the linear MPC's (paper eq. 19-22, :mod:`ilctrack.core.qp`) with the
nominal model's discrete ZOH RK4 step ``x_{t+1} = F(x_t, u_t)`` and output
``y_t = h(x_{t+1})`` (:class:`ilctrack.core.nonlinear.DiscreteOde`) in place of ``A``, ``B``,
``C``. At step k, from the measured state ``x_0 = x_k``::

    min_U  sum_{t=0..H-1} |r_{k+t} - h(x_{t+1})|_Q^2 + |u_t|_R^2
    s.t.   x_{t+1} = F(x_t, u_t),  u_min <= u_t <= u_max

**Successive linearisation** (:class:`SuccessiveLinearisationMPC`, the default): each stage
is linearised at a point ``(xb_t, ub_t)`` of the previous step's prediction shifted by
one (Diehl, Bock and Schloeder 2005, the real-time iteration's shift; Gros et al. 2020,
"From linear to nonlinear MPC: bridging the gap via the real-time iteration", sec. 4)::

    x_{t+1} ~ A_t x_t + B_t u_t + c_t,    c_t = F(xb_t, ub_t) - A_t xb_t - B_t ub_t
    y_t     ~ C_t x_{t+1} + d_t,          d_t = h(xp_t) - C_t xp_t,  xp_t = F(xb_t, ub_t)

with ``A_t = dF/dx``, ``B_t = dF/du`` at ``(xb_t, ub_t)`` and ``C_t = dh/dx`` at ``xp_t``
(so ``C_t A_t``, ``C_t B_t`` are the exact Jacobians of ``h(F(x, u))``): the H stages are
one mapped CasADi call (``Function.map``). Condensing the LTV model from the measured
``x_0`` (:func:`ltv_condense`) gives ``Y = Gamma U + y_free``, and the step is the condensed
QP of the linear MPC with a Hessian that changes every step,
``W = Gamma^T Qbar Gamma + Rbar``, ``g = Gamma^T Qbar (r - y_free)``, solved by
:func:`ilctrack.core.qp.solve_box_qp` (the unconstrained minimiser when inside the bounds,
DAQP otherwise). With a nominal model built ``compile: true``
(:attr:`~ilctrack.core.nonlinear.DiscreteOde.compiled`) the linearisation, the condensing and
``W``, ``g`` are one CasADi Function (:func:`condensed_step_function`) compiled by gcc and
cached on disk (:func:`ilctrack.core.nonlinear.compiled_function`): a step is then one
native call and the QP. ``passes > 1`` re-linearises along the nonlinear model's own trajectory
under the last solution and solves again (a Gauss-Newton / SQP step each pass); its fixed
point is a stationary point of the NLP above, so many passes reach the NLP's solution.
At a trial's first step the linearisation is along the model's trajectory under a zero
input. On a linear model every ``A_t, B_t, C_t`` is the model's, ``c_t = d_t = 0``, and
the step is the linear MPC's (a test holds them to 1e-9).

**The NLP** (:class:`NonlinearProgramMPC`, ``backend: nlp``, the reference): the problem
above by multiple shooting (the states of the horizon are variables, ``F`` the shooting
map), solved by IPOPT through CasADi's ``nlpsol`` with an exact Hessian, warm-started from
the previous step's solution shifted by one. Built once; each step sets the parameters
(the measured state and the reference window).

Solver outcomes are data: a QP or IPOPT failure raises
:class:`~ilctrack.core.solve.SolverFailure` (the run ends ``solver_failed`` with the trials so
far); a non-finite measured state or a prediction that escapes to non-finite values gives a
non-finite input (the run ends ``diverged``).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ilctrack.core.qp import solve_box_qp
from ilctrack.core.solve import SolverFailure, SolveStatus


def ltv_condense(
    A: np.ndarray,
    B: np.ndarray,
    c: np.ndarray,
    C: np.ndarray,
    d: np.ndarray,
    x0: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Condense the affine LTV model ``x_{t+1} = A_t x_t + B_t u_t + c_t``, ``y_t = C_t
    x_{t+1} + d_t`` over ``H`` steps from ``x_0``.

    ``A`` ``(H, n, n)``, ``B`` ``(H, n, m)``, ``c`` ``(H, n)``, ``C`` ``(H, p, n)``, ``d``
    ``(H, p)``, ``x0`` ``(n,)``. Returns ``(Gamma, y_free, Gamma_x, x_free)`` with the lifted
    outputs ``Y = Gamma U + y_free`` (``Gamma`` ``(H p, H m)``, ``y_free`` ``(H p,)``) and
    states ``X = Gamma_x U + x_free`` (``X`` = ``x_1 ... x_H`` flattened, ``Gamma_x`` ``(H n,
    H m)``), ``U`` = ``u_0 ... u_{H-1}`` flattened time-major (:mod:`ilctrack.core.signals`).

    ``Gamma_x``'s block (t, i) is ``A_t ... A_{i+1} B_i`` for ``i <= t`` (zero above):
    block row t is ``A_t`` times block row t - 1 (only its nonzero columns), with ``B_t``
    in its diagonal block; the free response rides along as one more column. (Measured
    against one block-triangular solve of the whole recursion: this is faster at H = 20.)
    """
    H, n, m = B.shape
    # Z[t] = [x_free_{t+1} | Gamma_x block row t]
    Z = np.zeros((H, n, 1 + H * m))
    Z[0, :, 0] = A[0] @ x0 + c[0]
    Z[0, :, 1 : 1 + m] = B[0]
    for t in range(1, H):
        k = 1 + t * m  # the columns that are nonzero in row t - 1
        np.matmul(A[t], Z[t - 1, :, :k], out=Z[t, :, :k])
        Z[t, :, 0] += c[t]
        Z[t, :, k : k + m] = B[t]
    # outputs: y_t = C_t x_{t+1} + d_t, the block diagonal of C_t applied block row by row
    CZ = np.matmul(C, Z)  # (H, p, 1 + H m)
    Gamma = CZ[:, :, 1:].reshape(-1, H * m)
    y_free = (CZ[:, :, 0] + d).reshape(-1)
    return Gamma, y_free, Z[:, :, 1:].reshape(-1, H * m), Z[:, :, 0].reshape(-1)


def _inside(U: np.ndarray, limits: tuple[float, float]) -> bool:
    """Whether every entry of ``U`` lies within ``limits`` (False for a NaN)."""
    return bool(limits[0] <= np.minimum.reduce(U) and np.maximum.reduce(U) <= limits[1])


class _Horizon:
    """What both nonlinear MPCs share: the model, the reference windows of a trial (held
    at the last sample past its end) and the weights."""

    def __init__(self, model, reference, x0, horizon, Q, R, input_limits) -> None:
        self.model, self.horizon = model, int(horizon)
        self.Q, self.R = np.asarray(Q, float), np.asarray(R, float)
        self.limits = input_limits
        self.x0 = np.asarray(x0, float)
        H = self.horizon
        self._window = np.vstack([reference, np.repeat(reference[-1:], H, 0)])
        self.n, self.m, self.p = model.nstates, model.ninputs, model.noutputs

    def window(self, k: int) -> np.ndarray:
        """The reference samples ``r_{k} ... r_{k+H-1}`` ``(H, p)`` the outputs of step k's
        horizon (``y_t = h(x_{t+1})``, the sample at (k + t + 1) dt) are scored against."""
        return self._window[k : k + self.horizon]


def _casadi_step(model) -> tuple[ca.Function, ca.Function]:
    """``(F, H)``: the discrete step ``(x, u) -> x_next`` and the output ``x -> y`` of a
    :class:`~ilctrack.core.nonlinear.DiscreteOde`, or of a linear
    :class:`~ilctrack.core.models.DiscreteStateSpace` written as CasADi Functions."""
    if hasattr(model, "F"):
        return model.F, model.H
    x = ca.SX.sym("x", model.nstates)
    u = ca.SX.sym("u", model.ninputs)
    F = ca.Function("F", [x, u], [ca.DM(model.A) @ x + ca.DM(model.B) @ u], ["x", "u"], ["x_next"])
    Hf = ca.Function("H", [x], [ca.DM(model.C) @ x], ["x"], ["y"])
    return F, Hf


# CasADi's JIT through the system C compiler (its "shell" compiler, gcc): the stage
# function compiled once at build (about a second for the arm at 2 RK4 substeps), its
# evaluation about 6x faster than CasADi's virtual machine (benchmarks/bench.py).
JIT_OPTIONS = {
    "jit": True,
    "compiler": "shell",
    "jit_cleanup": True,
    "jit_options": {"flags": ["-O1"], "verbose": False},
}


def jit_compiler() -> str | None:
    """The C compiler CasADi's JIT would call (gcc), or None when there is none."""
    import shutil

    return shutil.which("gcc")


def _cholesky_solve(W: ca.SX, g: ca.SX) -> ca.SX:
    """``W^{-1} g`` by the Cholesky factor ``W = L L^T`` (Golub and Van Loan, alg. 4.2.1,
    the row-oriented form) and the two triangular solves, written out in SX for a dense
    ``(s, s)`` ``W`` and ``(s,)`` ``g``. Only the lower triangle of ``W`` is read; a ``W``
    that is not positive definite gives a NaN (the square root of a negative pivot)."""
    size = W.shape[0]
    L = [[None] * size for _ in range(size)]
    for j in range(size):
        row_j = ca.vertcat(*L[j][:j]) if j else ca.SX(0, 1)
        L[j][j] = ca.sqrt(W[j, j] - ca.dot(row_j, row_j))
        for i in range(j + 1, size):
            row_i = ca.vertcat(*L[i][:j]) if j else ca.SX(0, 1)
            L[i][j] = (W[i, j] - ca.dot(row_i, row_j)) / L[j][j]
    y = []
    for i in range(size):  # L y = g
        known = ca.dot(ca.vertcat(*L[i][:i]), ca.vertcat(*y)) if i else 0
        y.append((g[i] - known) / L[i][i])
    x = [None] * size
    for i in reversed(range(size)):  # L^T x = y
        later = range(i + 1, size)
        known = (
            ca.dot(ca.vertcat(*[L[k][i] for k in later]), ca.vertcat(*x[i + 1 :]))
            if i + 1 < size
            else 0
        )
        x[i] = (y[i] - known) / L[i][i]
    return ca.vertcat(*x)


def condensed_step_function(
    stage: ca.Function, horizon: int, Q: np.ndarray, R: np.ndarray
) -> ca.Function:
    """The successive-linearisation step up to the QP as one CasADi Function, to compile once.

    ``stage``: ``(x, u) -> (x_next, A, B, y, C)`` (:class:`SuccessiveLinearisationMPC`'s);
    ``Q`` ``(p, p)``, ``R`` ``(m, m)``. Inputs ``x0`` ``(n,)``, ``ub`` ``(m, H)``, ``xb``
    ``(n, H)`` (the linearisation points, column t the stage t), ``r`` ``(H p,)`` (the
    reference window, time-major), ``offset`` ``(m,)`` (the stage is ``F(x, u + offset)``),
    ``target`` ``(H m,)`` (the input target ``U_s`` of the cost ``|u - u_s|_R^2``).
    Outputs, dense: ``W`` ``(H m, H m)`` and ``g`` ``(H m,)`` of the condensed QP
    ``1/2 U^T W U - g^T U`` (:meth:`SuccessiveLinearisationMPC.qp_terms`, plus ``Rbar U_s``
    in ``g``; ``W`` symmetric to the bit), ``Gamma_x^T`` ``(H m, H n)`` (so that its
    column-major memory is the C-ordered ``Gamma_x``) and ``x_free`` ``(H n,)`` of the
    predicted states (:func:`ltv_condense`), and the unconstrained minimiser ``W^{-1} g`` ``(H m,)``
    (:func:`_cholesky_solve`; NaN when ``W`` is not positive definite).

    The H stages are ``stage.map(H)`` (one stage in the generated code, called H times); the
    condensing is written out in SX from the stage Jacobians, the same recursion as
    :func:`ltv_condense` (``free_t = A_t free_{t-1} + c_t``, block ``(t, i) = A_t`` block
    ``(t - 1, i)``, ``B_t`` on the diagonal), its structural zeros (the blocks above the
    diagonal) never computed. Equal to the numpy path to rounding (tests: 1e-9)."""
    H = int(horizon)
    n, m = stage.size1_in(0), stage.size1_in(1)
    p = stage.size1_out(3)
    # the condensing, of the stage outputs as plain SX symbols
    xp = ca.SX.sym("xp", n, H)
    A_all, B_all = ca.SX.sym("A", n, H * n), ca.SX.sym("B", n, H * m)
    yp, C_all = ca.SX.sym("yp", p, H), ca.SX.sym("C", p, H * n)
    x0, ub, xb = ca.SX.sym("x0", n), ca.SX.sym("ub", m, H), ca.SX.sym("xb", n, H)
    r, target = ca.SX.sym("r", H * p), ca.SX.sym("target", H * m)
    Qm, Rm = ca.DM(np.asarray(Q, float)), ca.DM(np.asarray(R, float))
    free, blocks = None, []  # blocks[i]: block (t, i) of Gamma_x at the current t
    state_rows, free_rows, output_rows, output_free = [], [], [], []
    for t in range(H):
        A_t, B_t = A_all[:, t * n : (t + 1) * n], B_all[:, t * m : (t + 1) * m]
        C_t = C_all[:, t * n : (t + 1) * n]
        c_t = xp[:, t] - A_t @ xb[:, t] - B_t @ ub[:, t]  # module docstring: c_t, d_t
        d_t = yp[:, t] - C_t @ xp[:, t]
        free = (A_t @ x0 if t == 0 else A_t @ free) + c_t
        blocks = [A_t @ block for block in blocks] + [B_t]
        above = H - 1 - t  # zero blocks right of the diagonal
        state_rows.append(ca.horzcat(*blocks, *[ca.SX(n, m)] * above))
        free_rows.append(free)
        output_rows.append(ca.horzcat(*[C_t @ b for b in blocks], *[ca.SX(p, m)] * above))
        output_free.append(C_t @ free + d_t)
    Gamma_x, x_free = ca.vertcat(*state_rows), ca.vertcat(*free_rows)
    Gamma, y_free = ca.vertcat(*output_rows), ca.vertcat(*output_free)
    Rbar = ca.diagcat(*[Rm] * H)
    QGamma = ca.diagcat(*[Qm] * H) @ Gamma
    W = Gamma.T @ QGamma + Rbar
    W = (W + W.T) / 2  # as solve_box_qp symmetrises
    g = QGamma.T @ (r - y_free) + Rbar @ target
    W, g = ca.densify(W), ca.densify(g)
    condense = ca.Function(
        "mpc_condense",
        [xp, A_all, B_all, yp, C_all, x0, ub, xb, r, target],
        [W, g, ca.densify(Gamma_x.T), ca.densify(x_free), _cholesky_solve(W, g)],
        {"cse": True},
    )
    # the whole step: the mapped stages, then the condensing (MX: the stage appears once)
    X0, UB, XB = ca.MX.sym("x0", n), ca.MX.sym("ub", m, H), ca.MX.sym("xb", n, H)
    Rv, offset, Us = ca.MX.sym("r", H * p), ca.MX.sym("offset", m), ca.MX.sym("target", H * m)
    xp_, A_, B_, yp_, C_ = stage.map(H)(XB, UB + ca.repmat(offset, 1, H))
    outputs = condense(xp_, A_, B_, yp_, C_, X0, UB, XB, Rv, Us)
    return ca.Function(
        f"mpc_step_h{H}",
        [X0, UB, XB, Rv, offset, Us],
        list(outputs),
        ["x0", "ub", "xb", "r", "offset", "target"],
        ["W", "g", "Gamma_x_T", "x_free", "U_free"],
    )


class _CompiledStep:
    """A compiled :func:`condensed_step_function` with its numpy input and output arrays
    bound once to CasADi's buffer interface (:mod:`ilctrack.core.casadi_eval`; binding
    them at every call costs about as much as the condensing): a call copies the inputs in,
    evaluates natively and returns the output arrays themselves, ``W`` ``(H m, H m)``,
    ``g``, ``Gamma_x`` ``(H n, H m)``, ``x_free``, ``U_free``, valid until the next call
    (copy what is kept). A column-major ``(a, b)`` matrix is the C array ``(b, a)``: ``ub``
    ``(H, m)`` is the ``(m, H)`` input, ``W`` is symmetric and ``Gamma_x`` comes
    transposed (:func:`condensed_step_function`)."""

    def __init__(self, function: ca.Function, horizon: int, n: int, m: int, p: int) -> None:
        H = horizon
        self.function = function
        self.inputs = [np.zeros(n), np.zeros((H, m)), np.zeros((H, n)), np.zeros(H * p)]
        self.inputs += [np.zeros(m), np.zeros(H * m)]
        self.outputs = [np.zeros((H * m, H * m)), np.zeros(H * m), np.zeros((H * n, H * m))]
        self.outputs += [np.zeros(H * n), np.zeros(H * m)]
        self._buffer, self._evaluate = function.buffer()
        for i, a in enumerate(self.inputs):
            assert a.size == function.numel_in(i)
            self._buffer.set_arg(i, memoryview(a))
        for i, out in enumerate(self.outputs):
            assert out.size == function.nnz_out(i) == function.numel_out(i)
            self._buffer.set_res(i, memoryview(out))

    def __call__(self, x0, ub, xb, r, offset, target) -> tuple[np.ndarray, ...]:
        for into, value in zip(self.inputs, (x0, ub, xb, r, offset, target), strict=True):
            into[...] = value
        self._evaluate()
        if self._buffer.ret() != 0:
            raise RuntimeError(f"{self.function.name()}: CasADi's evaluation failed")
        return tuple(self.outputs)


class SuccessiveLinearisationMPC(_Horizon):
    """The successive-linearisation MPC of the module docstring, as a policy
    ``u_k = policy(k, x_k)`` (:class:`ilctrack.core.protocol.Policy`).

    ``model``: the nominal :class:`~ilctrack.core.nonlinear.DiscreteOde` (or a linear
    ``DiscreteStateSpace``); ``reference`` ``(N, p)``; ``Q`` ``(p, p)``, ``R`` ``(m, m)``;
    ``passes``: linearisations (and QPs) per step; ``jit``: compile the stage function
    (:data:`JIT_OPTIONS`). A model built ``compile: true`` (``model.compiled``) takes the
    compiled, disk-cached step of :func:`condensed_step_function` instead (built here, so
    a compiler that fails says so before the first step; ``jit`` is then not used).
    ``last_prediction`` holds the step's
    predicted inputs ``(H, m)`` and states ``x_1 ... x_H`` ``(H, n)``."""

    def __init__(
        self,
        model,
        *,
        reference,
        x0,
        horizon,
        Q,
        R,
        input_limits=None,
        passes: int = 1,
        jit: bool = False,
    ) -> None:
        super().__init__(model, reference, x0, horizon, Q, R, input_limits)
        H, n, m = self.horizon, self.n, self.m
        self.passes = int(passes)
        F, Hf = _casadi_step(model)
        x, u, z = ca.SX.sym("x", n), ca.SX.sym("u", m), ca.SX.sym("z", n)
        output_jacobian = ca.Function("dH", [z], [Hf(z), ca.jacobian(Hf(z), z)])
        xp = F(x, u)
        yp, Cp = output_jacobian(xp)
        outputs = [xp, ca.jacobian(xp, x), ca.jacobian(xp, u), yp, Cp]
        compiled = bool(getattr(model, "compiled", False))
        jit = jit and not compiled
        stage = ca.Function("stage", [x, u], outputs, JIT_OPTIONS if jit else {})
        self._compiled_step: _CompiledStep | None = None
        if compiled:  # the stage once more with common subexpressions merged (same values)
            stage = ca.Function("stage", [x, u], outputs, {"cse": True})
            function = model.compile_function(condensed_step_function(stage, H, self.Q, self.R))
            self._compiled_step = _CompiledStep(function, H, n, m, self.p)
        # the H stages in one call (outputs concatenated horizontally, block t in columns t)
        self._stages = stage.map(H)
        self._rollout = F.mapaccum("rollout", H)
        self._Rbar = np.kron(np.eye(H), self.R)
        self.last_prediction: tuple[np.ndarray, np.ndarray] | None = None
        self.qp_solves = 0  # steps that needed DAQP (a bound active)

    def reset(self) -> None:
        """A trial starts from the zero-input linearisation, not the last trial's."""
        self.last_prediction = None

    def linearisation(
        self, xb: np.ndarray, ub: np.ndarray, input_offset: np.ndarray | float = 0.0
    ) -> tuple[np.ndarray, ...]:
        """``(A, B, c, C, d)`` of the stages linearised at ``xb`` ``(H, n)``, ``ub`` ``(H, m)``
        (module docstring): one mapped CasADi call. With ``input_offset`` the stage is
        ``F(x, u + input_offset)``, linear in ``u`` with the same ``B_t``."""
        H, n, m, p = self.horizon, self.n, self.m, self.p
        xp, A, B, yp, C = self._stages(xb.T, (ub + input_offset).T)
        xp = np.asarray(xp).T  # (H, n)
        A = np.asarray(A).reshape(n, H, n).transpose(1, 0, 2)
        B = np.asarray(B).reshape(n, H, m).transpose(1, 0, 2)
        C = np.asarray(C).reshape(p, H, n).transpose(1, 0, 2)
        c = xp - np.einsum("tij,tj->ti", A, xb) - np.einsum("tij,tj->ti", B, ub)
        d = np.asarray(yp).T - np.einsum("tij,tj->ti", C, xp)
        return A, B, c, C, d

    def qp_terms(
        self, Gamma: np.ndarray, y_free: np.ndarray, r: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(W, g)`` of the condensed QP ``1/2 U^T W U - g^T U``: ``W = Gamma^T Qbar Gamma
        + Rbar``, ``g = Gamma^T Qbar (r - y_free)``; Qbar applied block by block (it is
        block diagonal), not as the ``(H p, H p)`` matrix."""
        H, p = self.horizon, self.p
        QGamma = np.matmul(self.Q, Gamma.reshape(H, p, -1)).reshape(H * p, -1)
        return Gamma.T @ QGamma + self._Rbar, QGamma.T @ (r - y_free)

    def rollout(self, x0: np.ndarray, ub: np.ndarray) -> np.ndarray:
        """The states ``x_0 ... x_{H-1}`` ``(H, n)`` of the model from ``x0`` under ``ub``."""
        X = np.asarray(self._rollout(x0, ub.T)).T  # x_1 ... x_H
        return np.vstack([x0[None, :], X[:-1]])

    def plan(
        self,
        k: int,
        x0: np.ndarray,
        input_offset: np.ndarray | None = None,
        input_target: np.ndarray | None = None,
    ) -> np.ndarray:
        """The optimal input sequence ``(H, m)`` of step k from the state ``x0``.

        ``input_offset`` ``(m,)``: the model is predicted with ``F(x, u + input_offset)``
        (offset-free MPC's estimated input disturbance); ``input_target`` ``(H, m)``: the
        input cost is ``|u - u_s|_R^2`` (its steady-state inputs), which adds ``Rbar U_s`` to
        ``g``."""
        H, m = self.horizon, self.m
        r = self.window(k).reshape(-1)
        offset = np.zeros(m) if input_offset is None else np.asarray(input_offset, float)
        if self.last_prediction is None:
            ub = np.zeros((H, m))
            xb = self.rollout(x0, ub + offset)
        else:  # the previous step's prediction, shifted by one (the last sample repeated)
            U_prev, X_prev = self.last_prediction
            ub = np.vstack([U_prev[1:], U_prev[-1:]])
            xb = np.vstack([x0[None, :], X_prev[:-1]])
        for j in range(self.passes):
            if j > 0:  # re-linearise along the model's own trajectory under the last U
                ub = U.reshape(H, m)  # noqa: F821 - set by the pass before
                xb = self.rollout(x0, ub + offset)
            if self._compiled_step is not None:
                target = 0.0 if input_target is None else np.ravel(input_target)
                W, g, Gamma_x, x_free, U = self._compiled_step(x0, ub, xb, r, offset, target)
                # the compiled minimiser when finite and inside the bounds, as solve_box_qp's
                # fast exit; otherwise solve_box_qp itself (DAQP, or its error if W is not
                # positive definite)
                usable = np.isfinite(U).all() if self.limits is None else _inside(U, self.limits)
                if usable:
                    U = U.copy()  # the buffer's next call overwrites it
                else:
                    U, used_daqp = solve_box_qp(W, g, self.limits, f"nonlinear MPC step {k}")
                    self.qp_solves += used_daqp
                continue
            A, B, c, C, d = self.linearisation(xb, ub, offset)
            Gamma, y_free, Gamma_x, x_free = ltv_condense(A, B, c, C, d, x0)
            W, g = self.qp_terms(Gamma, y_free, r)
            if input_target is not None:
                g = g + self._Rbar @ np.asarray(input_target, float).reshape(-1)
            U, used_daqp = solve_box_qp(W, g, self.limits, f"nonlinear MPC step {k}")
            self.qp_solves += used_daqp
        if self._compiled_step is None:
            self._last_qp = (A, C, Gamma, W, U)
        else:  # first_move_gain linearises again if it is asked (mpc_ilc's closed loop)
            self._last_qp = (xb, ub, offset, x0, W.copy(), U)
        X = (Gamma_x @ U + x_free).reshape(H, self.n)
        U = U.reshape(H, m)
        self.last_prediction = (U, X)
        return U

    def first_move_gain(self, active_tolerance: float = 1e-9) -> np.ndarray:
        """``du_0/dx_0`` ``(m, n)`` of the last step's plan: the derivative of its first move
        with respect to the measured state, the linearisation point held fixed. The QP's
        minimiser moves with ``g = Gamma^T Qbar (r - y_free(x_0))``, ``dy_free/dx_0`` the
        LTV free response ``[C_0 A_0; C_1 A_1 A_0; ...]``; inputs at a bound (within
        ``active_tolerance``) stay there, the others solve ``W_FF dU_F = dg_F``. It ignores
        how the linearisation point (the shifted prediction) moves with the past states:
        the derivative of the step's QP, not of the whole policy, which has memory."""
        if len(self._last_qp) == 6:  # the compiled step kept only its inputs and W
            xb, ub, offset, x0, W, U = self._last_qp
            A, B, c, C, d = self.linearisation(xb, ub, offset)
            Gamma = ltv_condense(A, B, c, C, d, x0)[0]
        else:
            A, C, Gamma, W, U = self._last_qp
        H, n, m, p = self.horizon, self.n, self.m, self.p
        transition, free = np.eye(n), np.empty((H, p, n))
        for t in range(H):
            transition = A[t] @ transition
            free[t] = C[t] @ transition
        QGamma = np.matmul(self.Q, Gamma.reshape(H, p, -1)).reshape(H * p, -1)
        dg = -QGamma.T @ free.reshape(H * p, n)  # (H m, n)
        inactive = np.ones(U.shape[0], bool)
        if self.limits is not None:
            lo, hi = self.limits
            inactive = (U > lo + active_tolerance) & (U < hi - active_tolerance)
        dU = np.zeros((U.shape[0], n))
        if inactive.any():
            dU[inactive] = np.linalg.solve(W[np.ix_(inactive, inactive)], dg[inactive])
        return dU[:m]

    def __call__(self, k: int, measurement: np.ndarray) -> np.ndarray:
        x0 = np.asarray(measurement, float)
        if not np.isfinite(x0).all():
            return np.full(self.m, np.nan)
        with np.errstate(all="ignore"):
            U = self.plan(k, x0)
        if not np.isfinite(U).all():
            self.last_prediction = None
        return U[0]


IPOPT_OPTIONS = {
    "print_time": False,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",  # no banner
    "ipopt.tol": 1e-10,
    "ipopt.acceptable_tol": 1e-10,
    "ipopt.constr_viol_tol": 1e-10,
    "ipopt.max_iter": 500,
    "ipopt.mu_strategy": "adaptive",
}


class NonlinearProgramMPC(_Horizon):
    """The NLP of the module docstring by multiple shooting and IPOPT, as a policy.

    Variables ``w = [x_0, u_0, x_1, u_1, ..., u_{H-1}, x_H]``; parameters ``[x_k; r]``
    (the measured state, the lifted reference window); constraints ``x_0 = x_k`` and
    ``x_{t+1} = F(x_t, u_t)``. Built once; each step warm-starts IPOPT from the previous
    step's primal and dual solution shifted by one. ``last_stats`` is IPOPT's last
    ``stats()``."""

    def __init__(self, model, *, reference, x0, horizon, Q, R, input_limits=None) -> None:
        super().__init__(model, reference, x0, horizon, Q, R, input_limits)
        H, n, m, p = self.horizon, self.n, self.m, self.p
        F, Hf = _casadi_step(model)
        X = [ca.MX.sym(f"x{t}", n) for t in range(H + 1)]
        U = [ca.MX.sym(f"u{t}", m) for t in range(H)]
        P = ca.MX.sym("p", n + H * p)
        xk, r = P[:n], ca.reshape(P[n:], p, H)
        Qm, Rm = ca.DM(self.Q), ca.DM(self.R)
        cost = 0
        gaps = [X[0] - xk]
        for t in range(H):
            x_next = F(X[t], U[t])
            gaps.append(X[t + 1] - x_next)
            e = r[:, t] - Hf(X[t + 1])
            cost = cost + ca.bilin(Qm, e, e) + ca.bilin(Rm, U[t], U[t])
        w = []
        for t in range(H):
            w += [X[t], U[t]]
        w.append(X[H])
        nlp = {"x": ca.vertcat(*w), "p": P, "f": cost, "g": ca.vertcat(*gaps)}
        self._solver = ca.nlpsol("mpc_nlp", "ipopt", nlp, IPOPT_OPTIONS)
        size = H * (n + m) + n
        self._size = size
        self._lbw, self._ubw = np.full(size, -np.inf), np.full(size, np.inf)
        u_index = np.concatenate([t * (n + m) + n + np.arange(m) for t in range(H)])
        x_index = np.setdiff1d(np.arange(size), u_index)
        self._u_index, self._x_index = u_index, x_index
        if input_limits is not None:
            self._lbw[u_index], self._ubw[u_index] = input_limits
        self._ng = (H + 1) * n
        self._warm: dict | None = None
        self.last_stats: dict | None = None

    def reset(self) -> None:
        self._warm = None

    def _shifted(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The warm start: the previous solution shifted by one stage (the last repeated),
        or, at a trial's first step, the model's trajectory under a zero input."""
        n, m, H = self.n, self.m, self.horizon
        if self._warm is None:
            F, _ = _casadi_step(self.model)
            w, x = np.zeros(self._size), x0
            for t in range(H):
                w[t * (n + m) : t * (n + m) + n] = x
                x = np.asarray(F(x, np.zeros(m))).reshape(-1)
            w[H * (n + m) :] = x
            return w, np.zeros(self._size), np.zeros(self._ng)
        w, lam_x, lam_g = (self._warm[key] for key in ("w", "lam_x", "lam_g"))
        stage = n + m
        w_s = np.concatenate([w[stage:], w[-stage:]])  # x_1 u_1 ... x_H, then u_{H-1} x_H
        lx = np.concatenate([lam_x[stage:], lam_x[-stage:]])
        lg = np.concatenate([lam_g[n:], lam_g[-n:]])
        w_s[:n] = x0
        return w_s, lx, lg

    def plan(self, k: int, x0: np.ndarray) -> np.ndarray:
        """The optimal input sequence ``(H, m)`` of step k from the state ``x0``;
        SolverFailure unless IPOPT converged."""
        w0, lam_x0, lam_g0 = self._shifted(x0)
        params = np.concatenate([x0, self.window(k).reshape(-1)])
        solution = self._solver(
            x0=w0,
            p=params,
            lbx=self._lbw,
            ubx=self._ubw,
            lbg=np.zeros(self._ng),
            ubg=np.zeros(self._ng),
            lam_x0=lam_x0,
            lam_g0=lam_g0,
        )
        stats = self._solver.stats()
        self.last_stats = stats
        if not stats.get("success", False):
            self._warm = None
            raise SolverFailure(
                f"nonlinear MPC step {k} (IPOPT)",
                SolveStatus.INACCURATE
                if "Maximum" in str(stats.get("return_status"))
                else SolveStatus.ERROR,
                str(stats.get("return_status")),
            )
        w = np.asarray(solution["x"]).reshape(-1)
        self._warm = {
            "w": w,
            "lam_x": np.asarray(solution["lam_x"]).reshape(-1),
            "lam_g": np.asarray(solution["lam_g"]).reshape(-1),
        }
        return w[self._u_index].reshape(self.horizon, self.m)

    def __call__(self, k: int, measurement: np.ndarray) -> np.ndarray:
        x0 = np.asarray(measurement, float)
        if not np.all(np.isfinite(x0)):
            return np.full(self.m, np.nan)
        return self.plan(k, x0)[0]


class ClosedLoopModel:
    """The nominal model under the successive-linearisation MPC with an additive
    feedforward ``f``, as a nonlinear model from ``f`` ``(N, m)`` to ``y`` ``(N, p)``:
    ``u_k = clip(MPC(k, x_k) + f_k)``, ``x_{k+1} = F(x_k, u_k)``, ``y[k] = h(x_{k+1})``
    (``mpc_ilc``'s closed loop, :class:`ilctrack.controllers.mpc.Feedforward`). It has the
    interface :class:`ilctrack.core.problem.TrackingProblem` asks of a nonlinear nominal
    model (``simulate``, ``linearise``), so a learning law learns ``f`` on it through
    ``G_at`` as on any nonlinear model.

    :meth:`linearise` gives the LTV model along the closed-loop trajectory::

        dx_{t+1} = (A_t - B_t D_t K_t) dx_t + B_t D_t df_t,   dy[t] = C_t dx_{t+1}

    with ``A_t``, ``B_t``, ``C_t`` the model's Jacobians, ``K_t = -du_0/dx_0`` the MPC's
    first-move gain at step t (:meth:`SuccessiveLinearisationMPC.first_move_gain`) and
    ``D_t`` zero on the inputs the clip holds at a limit. It is exact for a linear model (the
    MPC is then a fixed linear controller where no bound is active) and a first-order
    approximation otherwise: the MPC's linearisation point moves with the past states too,
    which ``K_t`` leaves out (docs/nonlinear.md states the measured difference)."""

    def __init__(self, model, policy: SuccessiveLinearisationMPC, limits=None) -> None:
        self.model, self.policy, self.limits = model, policy, limits
        self.dt = model.dt
        self.nstates, self.ninputs, self.noutputs = model.nstates, model.ninputs, model.noutputs

    def _run(self, f: np.ndarray, x0: np.ndarray, gains: bool):
        f = np.asarray(f, float).reshape(-1, self.ninputs)
        N, n, m = f.shape[0], self.nstates, self.ninputs
        policy = self.policy
        policy.reset()
        x = np.empty((N + 1, n))
        x[0] = x0
        u = np.empty((N, m))
        held = np.zeros((N, m), bool)
        K = np.zeros((N, m, n))
        with np.errstate(all="ignore"):
            for k in range(N):
                v = policy(k, x[k]) + f[k]
                if self.limits is not None:
                    held[k] = (v < self.limits[0]) | (v > self.limits[1])
                    v = np.clip(v, *self.limits)
                u[k] = v
                if gains and np.all(np.isfinite(x[k])):
                    K[k] = -policy.first_move_gain()
                x[k + 1] = self.model.step(x[k], v)
        return x, u, held, K

    def simulate(self, f: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States ``(N + 1, n)`` and outputs ``(N, p)`` of the closed loop under ``f``."""
        x, _, _, _ = self._run(f, x0, gains=False)
        return x, self.model.outputs(x[1:])

    def linearise(self, f: np.ndarray, x0: np.ndarray):
        """The closed loop's LTV model along its trajectory under ``f`` (class docstring)."""
        from ilctrack.core.ltv import LTVModel

        x, u, held, K = self._run(f, x0, gains=True)
        ltv = self.model.linearise(u, x0)  # A_t, B_t at (x_t, u_t), C_t at x_{t+1}
        B = ltv.B * (~held)[:, None, :]  # D_t: a clipped input does not move
        A = ltv.A - np.matmul(B, K)
        return LTVModel(A=A, B=B, C=ltv.C, states=x, outputs=ltv.outputs)


def steady_states(
    model, reference: np.ndarray, x_start: np.ndarray, *, tol: float = 1e-12, max_steps: int = 50
) -> tuple[np.ndarray, np.ndarray]:
    """The steady states ``x_s`` ``(N, n)`` and inputs ``u_s`` ``(N, m)`` of the discrete model
    for every reference sample ``r_k`` (``reference`` ``(N, p)``, ``p = m``):
    ``F(x_s, u_s) = x_s``, ``h(x_s) = r_k``, by Newton's method on those ``n + p`` equations
    in ``n + m`` unknowns, each sample started from the last one's solution (the first from
    ``x_start``, ``u = 0``). ValueError naming the sample where Newton does not reach
    ``tol`` (max-norm residual) in ``max_steps`` steps or its Jacobian is singular."""
    n, m, p = model.nstates, model.ninputs, model.noutputs
    x, u, r = ca.SX.sym("x", n), ca.SX.sym("u", m), ca.SX.sym("r", p)
    F, Hf = _casadi_step(model)
    residual = ca.vertcat(F(x, u) - x, Hf(x) - r)
    xu = ca.vertcat(x, u)
    newton = ca.Function("steady", [xu, r], [residual, ca.jacobian(residual, xu)])
    N = reference.shape[0]
    out = np.empty((N, n + m))
    z = np.concatenate([np.asarray(x_start, float), np.zeros(m)])
    for k in range(N):
        for _ in range(max_steps):
            res, J = (np.asarray(v) for v in newton(z, reference[k]))
            res = res.reshape(-1)
            if np.abs(res).max() <= tol * max(1.0, float(np.abs(reference[k]).max())):
                break
            try:
                z = z - np.linalg.solve(J, res)
            except np.linalg.LinAlgError:
                raise ValueError(
                    f"reference: the nominal model has no isolated steady state at the "
                    f"reference sample {k} (r = {reference[k].tolist()}): its steady-state "
                    "equations are singular there"
                ) from None
        else:
            raise ValueError(
                f"reference: no steady state of the nominal model reaches the reference "
                f"sample {k} (r = {reference[k].tolist()}; Newton's residual "
                f"{np.abs(res).max():.3g} after {max_steps} steps)"
            )
        out[k] = z
    return out[:, :n], out[:, n:]


class InputDisturbanceModel:
    """The nominal model with a constant input disturbance ``d`` as extra states, for the
    extended Kalman filter of nonlinear offset-free MPC: ``[x; d]_{k+1} = [F(x_k, u_k +
    d_k); d_k]``, ``y = h(x)`` (``F``, ``H`` CasADi Functions, as a DiscreteOde has)."""

    def __init__(self, model) -> None:
        n, m = model.nstates, model.ninputs
        self.nstates, self.ninputs, self.noutputs = n + m, m, model.noutputs
        self.dt = model.dt
        Fm, Hm = _casadi_step(model)
        z, u = ca.SX.sym("z", n + m), ca.SX.sym("u", m)
        x, d = z[:n], z[n:]
        self.F = ca.Function("F_aug", [z, u], [ca.vertcat(Fm(x, u + d), d)], ["x", "u"], ["x_next"])
        self.H = ca.Function("H_aug", [z], [Hm(x)], ["x"], ["y"])


class OffsetFreeMPC:
    """Nonlinear offset-free MPC as a policy on the augmented estimate ``[x^; d^]``: the
    successive-linearisation MPC predicting with ``F(x, u + d^)`` and the input cost
    ``|u - u_s|_R^2``, ``u_s = ubar(r) - d^`` (``ubar`` the model's steady input of each
    reference sample, :func:`steady_states`: with an input disturbance the steady state of
    a reference does not depend on ``d``, only its input does)."""

    def __init__(self, policy: SuccessiveLinearisationMPC, steady_inputs: np.ndarray) -> None:
        self.policy = policy
        H = policy.horizon
        self._ubar = np.vstack([steady_inputs, np.repeat(steady_inputs[-1:], H, 0)])
        self.n = policy.n

    def reset(self) -> None:
        self.policy.reset()

    def __call__(self, k: int, estimate: np.ndarray) -> np.ndarray:
        estimate = np.asarray(estimate, float)
        if not np.all(np.isfinite(estimate)):
            return np.full(self.policy.m, np.nan)
        x, d = estimate[: self.n], estimate[self.n :]
        target = self._ubar[k : k + self.policy.horizon] - d
        with np.errstate(all="ignore"):
            U = self.policy.plan(k, x, input_offset=d, input_target=target)
        if not np.all(np.isfinite(U)):
            self.policy.last_prediction = None
        return U[0]
