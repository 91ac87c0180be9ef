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
import scipy.linalg

from ilctrack.core.numerics import check_weight, weight_matrix


def kalman_gain(
    A: np.ndarray, C: np.ndarray, W: np.ndarray, V: np.ndarray, field: str = "controller.observer"
) -> tuple[np.ndarray, np.ndarray]:
    """``(L, P)``: the measurement-update gain and the prior covariance of the steady-state
    Kalman filter (module docstring). ValueError naming ``field`` when the filter DARE has
    no stabilising solution (``(A, C)`` not detectable, or ``(A, W^{1/2})`` with an
    uncontrollable mode on the unit circle)."""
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
