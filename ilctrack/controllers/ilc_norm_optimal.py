"""``ilc_norm_optimal``: norm-optimal ILC (Amann, Owens and Rogers 1996)::

    du = argmin ||e_k - G du||_Q^2 + ||du||_R^2 + ||u_k + du||_S^2
       = (G^T Q G + R + S)^{-1} (G^T Q e_k - S u_k)
    u_{k+1} = u_k + du

``S`` (default 0) weights the next input itself, the input cost of Amann, Owens and Rogers
(IterativeLearningControl2.jl's ``OptimizationILC`` with its rho): with S = 0 the law is
du = L e_k as below. With S > 0 the fixed point is not e = 0 but, on the nominal model
(G_actual = G), the input u* = (G^T Q G + S)^{-1} G^T Q (r - y_free) that minimises
||e||_Q^2 + ||u||_S^2: the input cost trades tracking for smaller inputs, and the
iteration on the input is u_{k+1} - u* = (I - (G^T Q G + R + S)^{-1} (G^T Q G_actual + S))
(u_k - u*), which check-contraction judges for this law when S > 0.

on the nominal model G, with Q = diag(q) over every sample (one weight per output) and
R = diag(r) (one weight per input). Lifted, du = L e_k with L = (G^T Q G + R)^{-1} G^T Q,
so e_{k+1} = (I - G_actual L) e_k (eq. 44).

Monotone convergence: when G_actual = G, I - G L = (I + G R^{-1} G^T Q)^{-1}, and
||e_{k+1}||_Q <= ||e_k||_Q / (1 + sigma_min^2) (sigma_min the least singular value of
Q^{1/2} G R^{-1/2}): the Q-norm of the error falls at every trial whatever the weights.
Under mismatch it falls monotonically in the Q-norm when ||Q^{1/2} (I - G_actual L)
Q^{-1/2}||_2 < 1; ``check-contraction`` reports ||I - G_actual L|| for this law (its
``law_operator``), which is that condition when q is one number for every output.

The gain is applied from a Cholesky factorisation of G^T Q G + R made once per run on the
dense G (``_dense_gain``), and above the dense size by a Riccati sweep over the trial on
the nominal state-space model (``_riccati_gain``: the same minimiser, O(N n^2) an update;
measured at N = 100,000: 4 updates and 5 trials in 1.2 s).
Diagnostic per update: ``predicted_error_ratio`` ||e_k - G du||_Q / ||e_k||_Q, the
nominal model's prediction of the next error.
"""

from __future__ import annotations

from typing import ClassVar, Literal

import numpy as np
from pydantic import Field

from ilctrack.config.schema import LearningConfig, Levels
from ilctrack.controllers.base import IterationOperator, LawDoc, LawSpec
from ilctrack.core.collocation import initial_input
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.protocol import State, Trial, Update
from ilctrack.core.signals import lift, unlift


class ILCNormOptimalConfig(LearningConfig):
    """Norm-optimal ILC: du = (G^T Q G + R + S)^{-1} (G^T Q e_k - S u_k) on the nominal model."""

    kind: Literal["ilc_norm_optimal"] = "ilc_norm_optimal"
    nonlinear_nominal: ClassVar[bool] = True  # see ScoredConfig
    Q: Levels = Field(1.0, description="Error weight: one number or one per output (> 0).")
    R: Levels = Field(1e-6, description="Input-change weight: one number or one per input (> 0).")
    S: Levels = Field(
        0.0,
        description="Input weight on ||u_{k+1}||_S^2: one number or one per input (>= 0); "
        "0 (the default): none, the error converges to 0.",
    )


Config = ILCNormOptimalConfig  # the name every law module gives its config model


def lifted_weights(levels: float | list[float], width: int, N: int) -> np.ndarray:
    """The diagonal ``(N width,)`` of a per-channel weight over every sample, time-major
    (ilctrack.core.signals)."""
    per_channel = np.broadcast_to(np.asarray(levels, dtype=float), (width,))
    return np.tile(per_channel, N)


def check_levels(levels, width: int, field: str, what: str, positive: bool = True) -> None:
    values = levels if isinstance(levels, list) else [levels]
    if isinstance(levels, list) and len(levels) != width:
        raise ValueError(
            f"{field}: must be one number or one per {what} ({width}), got {len(levels)}"
        )
    if any((v <= 0) if positive else (v < 0) for v in values):
        raise ValueError(f"{field}: must be {'> 0' if positive else '>= 0'}, got {levels}")


def _dense_gain(G: np.ndarray, q: np.ndarray, r: np.ndarray, s: np.ndarray):
    """(G^T Q G + R + S) factored once; ``apply(e, u)`` returns du = H^{-1} (G^T Q e - S u).
    Dense: G is a matrix here (to move to an operator path, solve with conjugate gradients).
    ``q``, ``r``, ``s`` are the lifted diagonal weights."""
    import scipy.linalg

    H = G.T @ (q[:, None] * G)
    H[np.diag_indices_from(H)] += r + s
    try:
        factor = scipy.linalg.cho_factor(H, check_finite=False)
    except np.linalg.LinAlgError as exc:  # R too small for a G that is (nearly) singular
        from ilctrack.core.solve import SolverFailure, SolveStatus

        raise SolverFailure("norm-optimal gain", SolveStatus.ILL_CONDITIONED, str(exc)) from None

    def apply(e: np.ndarray, u: np.ndarray) -> np.ndarray:
        return scipy.linalg.cho_solve(factor, G.T @ (q * e) - s * u, check_finite=False)

    return apply


def _operator_gain(
    G, q: np.ndarray, r: np.ndarray, s: np.ndarray, rtol: float = 1e-10, maxiter: int = 1000
):
    """``apply(e, u)`` returns du = (G^T Q G + R + S)^{-1} (G^T Q e - S u) by conjugate
    gradients on G's matvec and rmatvec (the LTV G of a nonlinear model above the dense
    size, whose Riccati sweep would be time-varying); SolverFailure (inaccurate) short of
    ``rtol``."""
    import scipy.sparse.linalg as spla

    from ilctrack.core.solve import SolverFailure, SolveStatus

    n = G.shape[1]
    normal = spla.LinearOperator(
        (n, n), matvec=lambda x: G.rmatvec(q * G.matvec(x)) + (r + s) * x, dtype=float
    )

    def apply(e: np.ndarray, u: np.ndarray) -> np.ndarray:
        rhs = G.rmatvec(q * e) - s * u
        du, info = spla.cg(normal, rhs, rtol=rtol, atol=0.0, maxiter=maxiter)
        if info != 0:
            raise SolverFailure(
                "norm-optimal update (CG)", SolveStatus.INACCURATE, f"no convergence in {maxiter}"
            )
        return du

    return apply


def _riccati_gain(model, N: int, q: np.ndarray, r: np.ndarray, s: np.ndarray):
    """``apply(e, u)`` returns du by a Riccati sweep over the trial, the state-space form of
    norm-optimal ILC (Amann, Owens and Rogers): du minimises
    sum_t ||e[t] - y[t]||_Q^2 + ||du[t]||_R^2 + ||u[t] + du[t]||_S^2 with
    x_{t+1} = A x_t + B du_t, x_0 = 0 and y[t] = C x_{t+1} = C A x_t + C B du_t (the
    package's signal convention). The input cost is du'S du + 2 (S u)'du + const: S joins R
    in the Riccati recursion and -S u[t] the linear term of each stage.

    The value function is V_t(x) = x'P_t x - 2 s_t'x + const and du_t = k_t - K_t x_t. P_t
    and K_t come from one backward recursion per run, stopped once P_t is stationary (to
    1e-14): the T samples before the end are time-varying, the rest use the stationary K.
    Each update is then one backward sweep for s_t and one forward simulation, both linear
    time-invariant outside the last T samples and run by :func:`ilctrack.core.models.propagate`,
    the last T by :class:`ilctrack.core.models.VaryingRecursion` (their gains fixed once):
    O(N n^2) with no Python loop over the trial and nothing of size N^2.
    ``q`` and ``r`` are the lifted weights (constant over the trial)."""
    from ilctrack.core.models import VaryingRecursion, propagate

    A, B, C = model.A, model.B, model.C
    p, m, n = C.shape[0], B.shape[1], A.shape[0]
    Q, R, S = np.diag(q[:p]), np.diag(r[:m]), s[:m]
    R = R + np.diag(S)
    Cx, Du = C @ A, C @ B
    P = np.zeros((n, n))
    gains: list[tuple[np.ndarray, np.ndarray]] = []  # (K_t, H_t^{-1}) from t = N-1 down
    while len(gains) < N:
        H = Du.T @ Q @ Du + R + B.T @ P @ B
        M = Du.T @ Q @ Cx + B.T @ P @ A
        H_inv = np.linalg.inv(H)
        K = H_inv @ M
        P_next = Cx.T @ Q @ Cx + A.T @ P @ A - M.T @ K
        P_next = (P_next + P_next.T) / 2
        gains.append((K, H_inv))
        settled = np.abs(P_next - P).max() <= 1e-14 * max(np.abs(P_next).max(), 1e-300)
        P = P_next
        if settled and len(gains) > 1:
            break
    T = len(gains) - 1  # samples N-T ... N-1 are time-varying; 0 ... N-T-1 stationary
    K_ss, H_ss = gains[-1]
    F = A - B @ K_ss
    QDu, QCx = Q @ Du, Q @ Cx
    # The time-varying end as two fixed recursions (VaryingRecursion, in blocks: no Python
    # loop over its T samples, 4903 at the paper's plant with dt = 1e-4). Step j of the
    # backward one is sample t = N-1-j: s_t = (A' - K_t' B') s_{t+1} + (c_t - K_t' b_t);
    # step i of the forward one is t = N-T+i: x_{t+1} = (A - B K_t) x_t + B k_t.
    K_tail = np.array([K for K, _ in gains[:T]]).reshape(T, m, n)  # j = 0 ... T-1
    H_tail = np.array([H_inv for _, H_inv in gains[:T]]).reshape(T, m, m)
    backward = VaryingRecursion(A.T[None] - np.transpose(K_tail, (0, 2, 1)) @ B.T)
    forward = VaryingRecursion(A[None] - B @ K_tail[::-1])
    tail = np.arange(N - 1, N - 1 - T, -1)  # t of backward step j

    def apply(e_lifted: np.ndarray, u_lifted: np.ndarray) -> np.ndarray:
        e = e_lifted.reshape(N, p)
        # Du^T Q e_t - S u_t (N, m), Cx^T Q e_t (N, n)
        b_all, c_all = e @ QDu - S * u_lifted.reshape(N, m), e @ QCx
        s_next = np.empty((N, n))  # s_{t+1} for every t
        k = np.empty((N, m))
        # the time-varying end, backward: b_t = Du' Q e_t + B' s_{t+1}, k_t = H_t^{-1} b_t
        b_tail = b_all[tail]
        forcing = c_all[tail] - np.einsum("jmn,jm->jn", K_tail, b_tail)
        s_tail = backward.run(forcing, np.zeros(n))  # s_tail[j] = s_{N-j}
        s_next[tail] = s_tail[:T]
        k[tail] = np.einsum("jab,jb->ja", H_tail, b_tail + s_tail[:T] @ B)
        s = s_tail[T]  # s_{N-T}
        head = N - T
        if head > 0:  # stationary: s_t = F' s_{t+1} + (c_t - K' b_t), run backward
            w = (c_all[:head] - b_all[:head] @ K_ss)[::-1]
            states = propagate(F.T, np.eye(n), w, s)  # states[j] = s_{head - j}
            s_next[:head] = states[:head][::-1]
            k[:head] = (b_all[:head] + s_next[:head] @ B) @ H_ss.T
        du = np.empty((N, m))
        x = np.zeros(n)
        if head > 0:  # x_{t+1} = (A - B K) x_t + B k_t
            xs = propagate(F, B, k[:head], x)
            du[:head] = k[:head] - xs[:head] @ K_ss.T
            x = xs[head]
        # the time-varying end, forward: du_t = k_t - K_t x_t
        x_tail = forward.run(k[head:] @ B.T, x)  # x_tail[i] = x_{head+i}
        du[head:] = k[head:] - np.einsum("imn,in->im", K_tail[::-1], x_tail[:T])
        return du.reshape(-1)

    return apply


class NormOptimalLaw:
    def __init__(self, problem: TrackingProblem, *, Q, R, S=0.0, init: str, max_iterations: int):
        model, N = problem.nominal, problem.N
        self.problem = problem
        self.G = problem.lifted_for("normal")  # dense or simulated: the measured crossover
        self.init = init
        self.max_trials = max_iterations + 1
        self.q = lifted_weights(Q, model.noutputs, N)
        self.r = lifted_weights(R, model.ninputs, N)
        self.s = lifted_weights(S, model.ninputs, N)
        if problem.dense_for("normal"):
            self._gain = _dense_gain(self.G.matrix, self.q, self.r, self.s)
        elif problem.linearised:
            self._gain = _operator_gain(self.G, self.q, self.r, self.s)
        else:
            self._gain = _riccati_gain(problem.nominal, N, self.q, self.r, self.s)
        self._ninputs = model.ninputs

    def start(self):
        return initial_input(self.problem, self.init), {}

    def requests(self, state: State, trial: Trial, measured):
        return ()

    def update(self, state: State, trial: Trial, measured) -> Update:
        e = lift(trial.e)
        if self.problem.linearised:  # a nonlinear model: G of its linearisation at u_k
            self.G = self.problem.G_at(trial.u)
            if self.problem.dense:
                self._gain = _dense_gain(self.G.matrix, self.q, self.r, self.s)
            else:
                self._gain = _operator_gain(self.G, self.q, self.r, self.s)
        du = self._gain(e, lift(trial.u))
        predicted = e - self.G.matvec(du)
        size = float(np.sqrt(e @ (self.q * e)))
        ratio = float(np.sqrt(predicted @ (self.q * predicted))) / max(size, np.finfo(float).tiny)
        return Update(trial.u + unlift(du, self._ninputs), state, {"predicted_error_ratio": ratio})


def check(params: Config, problem: TrackingProblem) -> None:
    model = problem.nominal
    check_levels(params.Q, model.noutputs, "controller.Q", "output")
    check_levels(params.R, model.ninputs, "controller.R", "input")
    check_levels(params.S, model.ninputs, "controller.S", "input", positive=False)
    type(problem.G).check_size(problem.N, model.ninputs, model.noutputs, "ilc_norm_optimal")


def build(params: Config, problem: TrackingProblem) -> NormOptimalLaw:
    return NormOptimalLaw(
        problem,
        Q=params.Q,
        R=params.R,
        S=params.S,
        init=params.init,
        max_iterations=params.max_iterations,
    )


def _hessian(params: Config, problem: TrackingProblem):
    model, N = problem.nominal, problem.N
    G = problem.G.matrix
    q = lifted_weights(params.Q, model.noutputs, N)
    r = lifted_weights(params.R, model.ninputs, N)
    s = lifted_weights(params.S, model.ninputs, N)
    return G, q, s, G.T @ (q[:, None] * G) + np.diag(r + s)


def learning_matrix(params: Config, problem: TrackingProblem) -> np.ndarray:
    """L = (G^T Q G + R + S)^{-1} G^T Q, dense."""
    G, q, _, H = _hessian(params, problem)
    return np.linalg.solve(H, G.T * q)


def input_matrix(params: Config, problem: TrackingProblem) -> np.ndarray | None:
    """F = (G^T Q G + R + S)^{-1} S of du = L e - F u, dense; None when S = 0."""
    _, _, s, H = _hessian(params, problem)
    if not np.any(s):
        return None
    return np.linalg.solve(H, np.diag(s))


SPEC = LawSpec(
    kind="ilc_norm_optimal",
    doc=LawDoc(
        label="ILC-NO",
        summary="norm-optimal ILC (Amann, Owens, Rogers): the input change minimising "
        "||e - G du||_Q^2 + ||du||_R^2 (+ ||u + du||_S^2) on the nominal model",
        equation="u_{k+1} = u_k + (G^T Q G + R + S)^{-1} (G^T Q e_k - S u_k)",
        model_required="nominal model (G_nominal)",
        plant_access="one open-loop trial per update",
    ),
    config=Config,
    build=build,
    check=check,
    operator=IterationOperator(
        learning_matrix=learning_matrix,
        input_matrix=input_matrix,
    ),
)
