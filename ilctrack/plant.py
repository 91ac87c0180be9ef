"""The actual plant: the one place in ilctrack where "reality" happens.

Controllers see the nominal model. The model-free ILC sees the plant only through
:meth:`Plant.run_trial`, as a black box that runs a trial. Every trial is counted.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ilctrack.models import DiscreteStateSpace


class Plant:
    """Runs trials on the actual system (paper eq. 23-24 and 26)."""

    def __init__(self, model: DiscreteStateSpace, x0: np.ndarray) -> None:
        self._model = model
        self._x0 = np.asarray(x0, dtype=float)
        self.trials = 0

    @property
    def ninputs(self) -> int:
        return self._model.ninputs

    @property
    def noutputs(self) -> int:
        return self._model.noutputs

    def run_trial(self, u: np.ndarray) -> np.ndarray:
        """Apply ``u`` ``(N, ninputs)`` open loop from ``x0``; return ``y`` ``(N, noutputs)``."""
        self.trials += 1
        # A diverging iteration may overflow; the runner reports non-finite errors.
        with np.errstate(over="ignore", invalid="ignore"):
            _, y = self._model.simulate(u, self._x0)
        return y

    def run_closed_loop(
        self, policy: Callable[[int, np.ndarray], np.ndarray], N: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """One trial under state feedback ``u_k = policy(k, x_k)`` (paper eq. 23-24).

        Returns the inputs ``(N, ninputs)`` and outputs ``(N, noutputs)``.
        """
        self.trials += 1
        model = self._model
        u = np.empty((N, model.ninputs))
        x = self._x0.copy()
        states = np.empty((N, model.nstates))
        with np.errstate(over="ignore", invalid="ignore"):
            for k in range(N):
                u[k] = policy(k, x)
                x = model.step(x, u[k])
                states[k] = x
            return u, states @ model.C.T
