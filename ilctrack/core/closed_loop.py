"""An MPC as a linear controller, and the closed loop it makes with a plant.

Without active input limits, every MPC of ilctrack moves first by ``u_k = K_r w_k - K
x^_k`` (:meth:`ilctrack.core.qp.CondensedQP.gains`): linear in the reference window ``w_k``
and in the state it acts on, ``x^_k`` (the measured state, or the estimate of a Kalman
filter on the nominal or the disturbance-augmented model, :mod:`ilctrack.core.observers`).
A feedforward ``f`` added to its input (``mpc_ilc``) therefore reaches the output through
a linear time-invariant system, whatever the reference does: the deviation from the
trial with ``f = 0`` obeys, for the plant ``(A_p, B_p, C_p)``, the measurement
``m_k = M_p x_k`` (``M_p = C_p`` for output feedback, ``I`` for state feedback) and the
estimator ``(A_m, B_m, C_m, L)``::

    x^_k    = (I - L C_m) z_k + L M_p x_k
    u_k     = -K x^_k + f_k
    x_{k+1} = A_p x_k + B_p u_k,   z_{k+1} = A_m x^_k + B_m u_k,   y[k] = C_p x_{k+1}

(with state feedback ``x^_k = x_k`` and there is no ``z``). :func:`closed_loop` returns
that system from ``f`` to ``y``; on the nominal model it is what ``mpc_ilc`` learns on,
on the actual plant what check-contraction compares it with. It is exact for the
deviations: both trials start from the same state and estimate, so the estimator's
missing measurement at k = 0 changes nothing (a test holds it to closed-loop
simulations of the real policy).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ilctrack.core.models import DiscreteStateSpace


@dataclass(frozen=True)
class LinearMPC:
    """The MPC without limits: first-move state gain ``K`` ``(m, nz)`` on ``x^``, and the
    estimator's model ``A_m`` ``(nz, nz)``, ``B_m`` ``(nz, m)``, ``C_m`` ``(p, nz)`` and
    gain ``L`` ``(nz, p)`` (all None for state feedback)."""

    K: np.ndarray
    A_m: np.ndarray | None = None
    B_m: np.ndarray | None = None
    C_m: np.ndarray | None = None
    L: np.ndarray | None = None

    @property
    def output_feedback(self) -> bool:
        return self.L is not None


def closed_loop(plant: DiscreteStateSpace, law: LinearMPC) -> DiscreteStateSpace:
    """The closed loop from an additive input ``f`` to the output ``y`` (module docstring).

    With state feedback the plant's state must be what the MPC measures (same size as
    ``K``'s columns); ValueError otherwise."""
    A, B, C, K = plant.A, plant.B, plant.C, law.K
    if not law.output_feedback:
        if K.shape[1] != plant.nstates:
            raise ValueError(
                f"plant: state-feedback MPC measures {K.shape[1]} states, the plant has "
                f"{plant.nstates}; give the MPC an observer to run on this plant"
            )
        return DiscreteStateSpace(A=A - B @ K, B=B, C=C, dt=plant.dt)
    L, Cm, Am, Bm = law.L, law.C_m, law.A_m, law.B_m
    nz = Am.shape[0]
    LM = L @ C  # x^ from the plant state
    Iz = np.eye(nz) - L @ Cm  # x^ from the prediction z
    A_cl = np.block(
        [
            [A - B @ K @ LM, -B @ K @ Iz],
            [(Am - Bm @ K) @ LM, (Am - Bm @ K) @ Iz],
        ]
    )
    B_cl = np.vstack([B, Bm])
    C_cl = np.hstack([C, np.zeros((C.shape[0], nz))])
    return DiscreteStateSpace(A=A_cl, B=B_cl, C=C_cl, dt=plant.dt)
