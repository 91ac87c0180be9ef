"""Linear time-invariant models: zero-order-hold discretisation, simulation, lifted maps.

Shapes follow :mod:`ilctrack.signals`. Matrices keep their textbook letters; dimensions
are ``nstates``, ``ninputs``, ``noutputs``; the sample time is ``dt``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.signal


@dataclass(frozen=True)
class StateSpace:
    """Continuous-time ``dx/dt = A x + B u``, ``y = C x`` (paper eq. 5-6)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray

    def discretize(self, dt: float) -> DiscreteStateSpace:
        """Exact zero-order-hold discretisation (paper eq. 11-12), by scipy."""
        ninputs, noutputs = self.B.shape[1], self.C.shape[0]
        D = np.zeros((noutputs, ninputs))
        Ad, Bd, Cd, _, _ = scipy.signal.cont2discrete((self.A, self.B, self.C, D), dt, "zoh")
        return DiscreteStateSpace(A=Ad, B=Bd, C=Cd, dt=dt)


@dataclass(frozen=True)
class DiscreteStateSpace:
    """Discrete-time ``x_{k+1} = A x_k + B u_k``, ``y_k = C x_k`` (paper eq. 11-12)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    dt: float

    @property
    def nstates(self) -> int:
        return self.A.shape[0]

    @property
    def ninputs(self) -> int:
        return self.B.shape[1]

    @property
    def noutputs(self) -> int:
        return self.C.shape[0]

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One step of eq. 11: the next state."""
        return self.A @ x + self.B @ u

    def simulate(self, u: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Run eq. 11-12 from ``x0`` under ``u`` ``(N, ninputs)``.

        Returns the states ``(N + 1, nstates)`` (``x_0 ... x_N``) and the outputs
        ``(N, noutputs)`` (``y_1 ... y_N``, see :mod:`ilctrack.signals`).
        """
        u = np.asarray(u, dtype=float)
        x = np.empty((u.shape[0] + 1, self.nstates))
        x[0] = x0
        A, B = self.A, self.B
        for k in range(u.shape[0]):
            x[k + 1] = A @ x[k] + B @ u[k]
        return x, x[1:] @ self.C.T

    def markov_parameters(self, N: int) -> np.ndarray:
        """``C A^k B`` for ``k = 0 ... N-1``, shape ``(N, noutputs, ninputs)``."""
        out = np.empty((N, self.noutputs, self.ninputs))
        AkB = self.B.copy()
        for k in range(N):
            out[k] = self.C @ AkB
            AkB = self.A @ AkB
        return out

    def lifted(self, N: int) -> np.ndarray:
        """The lifted input-output matrix ``G`` of paper eq. 17, ``(N p, N m)``.

        Block ``(i, j)`` is ``C A^{i-j} B`` for ``i >= j`` and zero above the diagonal,
        so that ``lift(y) = G @ lift(u) + d`` (eq. 14).
        """
        markov = self.markov_parameters(N)
        lag = np.arange(N)[:, None] - np.arange(N)[None, :]
        blocks = markov[np.clip(lag, 0, None)] * (lag >= 0)[:, :, None, None]
        p, m = self.noutputs, self.ninputs
        return blocks.transpose(0, 2, 1, 3).reshape(N * p, N * m)

    def free_response(self, x0: np.ndarray, N: int) -> np.ndarray:
        """``C A^k x0`` for ``k = 1 ... N``, shape ``(N, noutputs)``.

        Lifted, this is ``d`` of eq. 14. The paper's eq. 18 prints ``k = 0 ... N``
        (N + 1 blocks); ``k = 1 ... N`` is the one that fits Y = [y_1 ... y_N].
        """
        out = np.empty((N, self.noutputs))
        x = np.asarray(x0, dtype=float)
        for k in range(N):
            x = self.A @ x
            out[k] = self.C @ x
        return out
