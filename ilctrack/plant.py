"""The actual plant: the one place in ilctrack where "reality" happens.

:class:`SimulatedPlant` is a trial source (:class:`ilctrack.sources.TrialSource`): it runs
inputs open loop and policies closed loop on the actual model, and counts every trial.
Controllers see the nominal model; nothing but the trial loop holds a source.
"""

from __future__ import annotations

import numpy as np

from ilctrack.controllers.base import Policy
from ilctrack.models import DiscreteStateSpace


class SimulatedPlant:
    """Runs trials on the actual system (paper eq. 23-24 and 26). A closed-loop policy
    measures the full state (the paper's MPC assumes it)."""

    def __init__(self, model: DiscreteStateSpace, x0: np.ndarray) -> None:
        self._model = model
        self._x0 = np.asarray(x0, dtype=float)
        self.ninputs, self.noutputs = model.ninputs, model.noutputs
        self.trials = 0

    def run(self, u: np.ndarray) -> np.ndarray:
        self.trials += 1
        # A diverging iteration may overflow; the runner reports non-finite errors.
        with np.errstate(over="ignore", invalid="ignore"):
            _, y = self._model.simulate(u, self._x0)
        return y

    def run_closed_loop(self, policy: Policy, N: int) -> tuple[np.ndarray, np.ndarray]:
        self.trials += 1
        model = self._model
        policy.reset()
        u = np.empty((N, model.ninputs))
        x = self._x0.copy()
        states = np.empty((N, model.nstates))
        with np.errstate(over="ignore", invalid="ignore"):
            for k in range(N):
                u[k] = policy(k, x)
                x = model.step(x, u[k])
                states[k] = x
            return u, states @ model.C.T
