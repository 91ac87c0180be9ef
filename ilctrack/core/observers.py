"""State estimation for output-feedback MPC: the steady-state Kalman filter.

The model the estimator runs (the nominal model, or the nominal model augmented with a
disturbance state for offset-free MPC) is ``x_{k+1} = A x_k + B u_k + w_k`` with the
measurement ``m_k = C x_k + v_k``, ``w ~ N(0, W)``, ``v ~ N(0, V)``. ``W`` and ``V`` are
tuning knobs of the config (the plant's real noise is never known to a controller).

The prior covariance ``P`` of the steady-state filter solves the filter DARE

    P = A P A^T - A P C^T (C P C^T + V)^{-1} C P A^T + W

(``scipy.linalg.solve_discrete_are(A^T, C^T, W, V)``, its dual form), and the gain of the
measurement update is ``L = P C^T (C P C^T + V)^{-1}``. The estimator is the "current"
form: at step k it corrects its prediction with the measurement of x_k, then the
controller uses the corrected estimate, then it predicts with the input applied::

    x^_k     = z_k + L (m_k - C z_k)            (measurement update)
    z_{k+1}  = A x^_k + B u_k                    (time update)

Timing (see :mod:`ilctrack.core.signals`): the output sample ``y[k-1] = C x_k`` is the
measurement of x_k, so at step k >= 1 the estimator corrects with the output recorded
one sample earlier, and at step 0 there is no measurement yet: ``x^_0 = z_0``, the
config's x0 (the disturbance estimate at zero). That is why the whole output-feedback
loop uses only samples that are recorded.
"""

from __future__ import annotations

import numpy as np

from ilctrack.core.numerics import check_weight, weight_matrix


def kalman_gain(
    A: np.ndarray, C: np.ndarray, W: np.ndarray, V: np.ndarray, field: str = "controller.observer"
) -> tuple[np.ndarray, np.ndarray]:
    """``(L, P)``: the measurement-update gain and the prior covariance of the steady-state
    Kalman filter (module docstring). ValueError naming ``field`` when the filter DARE has
    no stabilising solution (``(A, C)`` not detectable, or ``(A, W^{1/2})`` with an
    uncontrollable mode on the unit circle)."""
    import scipy.linalg

    try:
        with np.errstate(all="ignore"):
            P = scipy.linalg.solve_discrete_are(A.T, C.T, W, V)
    except (np.linalg.LinAlgError, ValueError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(
            f"{field}: the steady-state Kalman filter does not exist for this model "
            f"(the filter Riccati equation has no stabilising solution: {first}); the "
            "model must be detectable from the measurement, and every mode on the unit "
            "circle must be driven by process_noise"
        ) from None
    P = (P + P.T) / 2
    S = C @ P @ C.T + V
    L = np.linalg.solve(S, C @ P).T  # P C^T S^{-1}, S symmetric
    if not np.all(np.isfinite(L)):
        raise ValueError(f"{field}: the Kalman gain is not finite for this model")
    return L, P


def covariance(value, size: int, field: str) -> np.ndarray:
    """A covariance from the config: a scalar ``s`` (``s I``) or a ``size x size`` matrix,
    symmetric PSD (ValueError naming ``field`` otherwise)."""
    check_weight(value, (size,), field)
    return weight_matrix(value, size)


class KalmanEstimator:
    """The steady-state filter of the module docstring, run one step at a time.

    ``correct(m)`` returns ``x^_k`` (``m`` None: no measurement at this step),
    ``predict(x_hat, u)`` advances to ``z_{k+1}``; ``reset()`` returns to ``z0``."""

    def __init__(
        self, A: np.ndarray, B: np.ndarray, C: np.ndarray, L: np.ndarray, z0: np.ndarray
    ) -> None:
        self.A, self.B, self.C, self.L = A, B, C, L
        self.z0 = np.asarray(z0, dtype=float)
        self.z = self.z0.copy()

    @property
    def nstates(self) -> int:
        return self.A.shape[0]

    def reset(self) -> None:
        self.z = self.z0.copy()

    def correct(self, measurement: np.ndarray | None) -> np.ndarray:
        if measurement is None:
            return self.z
        return self.z + self.L @ (measurement - self.C @ self.z)

    def predict(self, x_hat: np.ndarray, u: np.ndarray) -> None:
        self.z = self.A @ x_hat + self.B @ u


class ExtendedKalmanEstimator:
    """The extended Kalman filter on a nonlinear model (:class:`~ilctrack.core.nonlinear.
    DiscreteOde`: ``x_{k+1} = F(x_k, u_k) + w_k``, ``m_k = h(x_k) + v_k``), in the current
    form of :class:`KalmanEstimator` and with its interface (``correct``, ``predict``,
    ``reset``). With the prior ``z_k``, ``P_k``::

        C_k     = dh/dx(z_k),  L_k = P_k C_k^T (C_k P_k C_k^T + V)^{-1}
        x^_k    = z_k + L_k (m_k - h(z_k))                       (measurement update)
        P^_k    = (I - L_k C_k) P_k (I - L_k C_k)^T + L_k V L_k^T    (Joseph form)
        z_{k+1} = F(x^_k, u_k),  A_k = dF/dx(x^_k, u_k)
        P_{k+1} = A_k P^_k A_k^T + W                              (time update)

    (Simon, "Optimal State Estimation", 2006, sec. 13.2, the hybrid/discrete EKF.) The mean
    is propagated through the nonlinear model exactly; the covariance and the gain only to
    first order (the linearisation at the current estimate), so the filter is not optimal and
    its covariance is not the error's. ``P0`` is the covariance of ``z0``. On a linear
    model, with ``P0`` the steady-state filter's prior ``P`` (or its posterior ``(I - L C) P``
    when step 0 has no measurement, as in the MPC's loop) every ``L_k`` is that filter's
    ``L``, and the estimates are its estimates (a test holds them to 1e-12).
    """

    def __init__(self, model, W: np.ndarray, V: np.ndarray, P0: np.ndarray, z0: np.ndarray):
        import casadi as ca

        self.model, self.W, self.V = model, np.asarray(W, float), np.asarray(V, float)
        self.P0 = np.asarray(P0, float)
        self.z0 = np.asarray(z0, dtype=float)
        x, u = ca.SX.sym("x", model.nstates), ca.SX.sym("u", model.ninputs)
        x_next, y = model.F(x, u), model.H(x)
        self._step = ca.Function("ekf_step", [x, u], [x_next, ca.jacobian(x_next, x)])
        self._output = ca.Function("ekf_output", [x], [y, ca.jacobian(y, x)])
        self.reset()

    @property
    def nstates(self) -> int:
        return self.model.nstates

    def reset(self) -> None:
        self.z, self.P = self.z0.copy(), self.P0.copy()
        self._P_post = self.P

    def correct(self, measurement: np.ndarray | None) -> np.ndarray:
        if measurement is None:
            self._P_post = self.P
            return self.z
        y, C = (np.asarray(v) for v in self._output(self.z))
        S = C @ self.P @ C.T + self.V
        try:
            L = np.linalg.solve(S, C @ self.P).T  # P C^T S^{-1}, S symmetric
        except np.linalg.LinAlgError:  # an estimate that escaped: the run reports it
            return np.full(self.nstates, np.nan)
        I_LC = np.eye(self.nstates) - L @ C
        self._P_post = I_LC @ self.P @ I_LC.T + L @ self.V @ L.T
        return self.z + L @ (measurement - y.reshape(-1))

    def predict(self, x_hat: np.ndarray, u: np.ndarray) -> None:
        x_next, A = (np.asarray(v) for v in self._step(x_hat, u))
        self.z = x_next.reshape(-1)
        P = A @ self._P_post @ A.T + self.W
        self.P = (P + P.T) / 2


def unobservable_step(A: np.ndarray, C: np.ndarray, rtol: float = 1e-9) -> int | None:
    """The first step t at which the LTV model ``x_{t+1} = A_t x_t``, ``m_t = C_t x_t``
    (``A`` ``(N, n, n)``, ``C`` ``(N, p, n)``) cannot recover ``x_t`` from the ``n``
    measurements ``m_t ... m_{t+n-1}`` (its observability matrix ``[C_t; C_{t+1} A_t; ...]``
    has rank below n: its n-th singular value at most ``rtol`` times the largest), or None when
    every window of the trajectory is observable."""
    N, n = A.shape[0], A.shape[1]
    for t in range(max(1, N - n + 1)):
        rows, transition = [], np.eye(n)
        for j in range(t, min(t + n, N)):
            rows.append(C[j] @ transition)
            transition = A[j] @ transition
        s = np.linalg.svd(np.vstack(rows), compute_uv=False)
        if len(s) < n or not s[n - 1] > rtol * s[0]:
            return t
    return None
