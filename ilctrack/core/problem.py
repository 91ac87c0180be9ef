"""The tracking problem: everything a controller is allowed to know.

A controller gets the nominal model, the reference, the initial state and the input
limits. It never gets the actual plant; see :mod:`ilctrack.experiment.plant`.

The nominal model is LTI (:class:`~ilctrack.core.models.DiscreteStateSpace`) or nonlinear
(:class:`~ilctrack.core.nonlinear.DiscreteOde`, ``kind: ode``). A model-based law asks
:meth:`TrackingProblem.G_at` for the lifted operator at its current input: the constant
``G`` of eq. 17 for an LTI model, and for a nonlinear one the lifted LTV operator of the
linearisation along the trajectory the model predicts for that input, from ``x0``
(:mod:`ilctrack.core.ltv`): ``y(u + du) = y(u) + G_at(u) du + O(|du|^2)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

from ilctrack.core.ltv import DenseLTVLifted, SimulatedLTVLifted, ltv_lifted_operator
from ilctrack.core.models import DiscreteStateSpace
from ilctrack.core.operators import DenseLifted, SimulatedLifted, lifted_operator

if TYPE_CHECKING:
    from ilctrack.core.collocation import CollocationPlan
    from ilctrack.core.nonlinear import DiscreteOde  # casadi: imported where it is used


@dataclass(frozen=True)
class TrackingProblem:
    nominal: DiscreteStateSpace | DiscreteOde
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

    @property
    def linearised(self) -> bool:
        """Whether the nominal model is nonlinear, so that G depends on the input."""
        return not isinstance(self.nominal, DiscreteStateSpace)

    @cached_property
    def G(self) -> DenseLifted | SimulatedLifted | DenseLTVLifted | SimulatedLTVLifted:
        """G_nominal of paper eq. 17 as an operator (built on first use); for a nonlinear
        model, the linearisation along the zero input (``G_at(0)``)."""
        if self.linearised:
            return self.G_at(np.zeros((self.N, self.nominal.ninputs)))
        return lifted_operator(self.nominal, self.N, self.representation)

    def G_at(self, u: np.ndarray):
        """The lifted operator at the input ``u`` ``(N, ninputs)``: ``G`` for an LTI model;
        for a nonlinear one, the LTV operator of the model linearised along its own
        trajectory from ``x0`` under ``u`` (module docstring), remembered for the last
        input asked."""
        if not self.linearised:
            return self.G
        u = np.ascontiguousarray(u, dtype=float)
        key = u.tobytes()
        cache = self.__dict__.setdefault("_linearisation", {})
        if cache.get("key") != key:
            ltv = self.nominal.linearise(u, self.x0)
            cache.update(key=key, G=ltv_lifted_operator(ltv, self.representation))
        return cache["G"]

    @property
    def dense(self) -> bool:
        """Whether ``G`` is (or will be) the dense matrix."""
        return self.representation == "lifted" or (
            self.representation == "auto"
            and DenseLifted.fits(self.N, self.nominal.ninputs, self.nominal.noutputs)
        )

    @property
    def nominal_lifted(self) -> np.ndarray:
        """G_nominal of paper eq. 17 as a dense ``(N noutputs, N ninputs)`` matrix."""
        return self.G.matrix
