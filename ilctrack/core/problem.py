"""The tracking problem: everything a controller is allowed to know.

A controller gets the nominal model, the reference, the initial state and the input
limits. It never gets the actual plant; see :mod:`ilctrack.experiment.plant`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

from ilctrack.core.models import DiscreteStateSpace
from ilctrack.core.operators import DenseLifted, SimulatedLifted, lifted_operator, prefers_dense

if TYPE_CHECKING:
    from ilctrack.core.collocation import CollocationPlan


@dataclass(frozen=True)
class TrackingProblem:
    nominal: DiscreteStateSpace
    reference: np.ndarray  # (N, noutputs), see ilctrack.core.signals
    x0: np.ndarray  # (nstates,)
    input_limits: tuple[float, float] | None
    collocation: CollocationPlan | None = None  # for init: dc and the dc controller
    # how G is held: "lifted" (dense), "operator" (simulated) or "auto" (dense while it
    # fits); see ilctrack.core.operators
    representation: str = "auto"
    # the output moves with zero input even from x0 = 0 (mpc_ilc's closed loop, driven by
    # its reference): a law that measures G v subtracts the free response then too
    driven: bool = False

    @property
    def has_free_response(self) -> bool:
        """Whether a zero input gives a nonzero output (x0 != 0, or a driven system)."""
        return self.driven or bool(np.any(self.x0))

    @property
    def N(self) -> int:
        return self.reference.shape[0]

    @property
    def dt(self) -> float:
        return self.nominal.dt

    @cached_property
    def G(self) -> DenseLifted | SimulatedLifted:
        """G_nominal of paper eq. 17 as an operator (built on first use)."""
        return lifted_operator(self.nominal, self.N, self.representation)

    @property
    def dense(self) -> bool:
        """Whether ``G`` is (or will be) the dense matrix."""
        return self.dense_for("default")

    def dense_for(self, use: str) -> bool:
        """Whether G is held dense for ``use`` (see ilctrack.core.operators.AUTO_DENSE_ROWS)."""
        model = self.nominal
        return prefers_dense(self.representation, self.N, model.ninputs, model.noutputs, use)

    def lifted_for(self, use: str) -> DenseLifted | SimulatedLifted:
        """G_nominal as held for ``use``: ``G`` itself when the choice is the same, else the
        other representation (built once per use)."""
        if self.dense_for(use) == self.dense:
            return self.G
        cache = self.__dict__.setdefault("_operators", {})
        if use not in cache:
            cache[use] = lifted_operator(self.nominal, self.N, self.representation, use)
        return cache[use]

    @property
    def nominal_lifted(self) -> np.ndarray:
        """G_nominal of paper eq. 17 as a dense ``(N noutputs, N ninputs)`` matrix."""
        return self.G.matrix
