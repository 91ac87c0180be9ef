"""Trial sources: what runs a trial and returns what was measured.

The trial loop talks to a source only; a law never does (it returns
:class:`~ilctrack.controllers.base.Request` objects that the loop runs here). The simulated
plant (:class:`ilctrack.experiment.plant.SimulatedPlant`) is one source; a machine that reports
measured trials is another.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ilctrack.core.protocol import Policy


class TrialSource(Protocol):
    ninputs: int
    noutputs: int
    trials: int  # trials run so far, every kind counted

    def run(self, u: np.ndarray) -> np.ndarray:
        """Apply ``u`` ``(N, ninputs)`` open loop; return the measured ``y`` ``(N, noutputs)``."""
        ...

    def run_closed_loop(self, policy: Policy, N: int) -> tuple[np.ndarray, np.ndarray]:
        """One trial under ``u_k = policy(k, measurement_k)``; return ``(u, y)``."""
        ...
