"""The tracking problem: everything a controller is allowed to know.

A controller gets the nominal model, the reference, the initial state and the input
limits. It never gets the actual plant; see :mod:`ilctrack.plant`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ilctrack.models import DiscreteStateSpace


@dataclass(frozen=True)
class TrackingProblem:
    nominal: DiscreteStateSpace
    reference: np.ndarray  # (N, noutputs), see ilctrack.signals
    x0: np.ndarray  # (nstates,)
    input_limits: tuple[float, float] | None

    @property
    def N(self) -> int:
        return self.reference.shape[0]

    @cached_property
    def nominal_lifted(self) -> np.ndarray:
        """G_nominal of paper eq. 17, ``(N noutputs, N ninputs)``."""
        return self.nominal.lifted(self.N)

    @cached_property
    def nominal_free_response(self) -> np.ndarray:
        """d_nominal of eq. 14 as ``(N, noutputs)``."""
        return self.nominal.free_response(self.x0, self.N)
