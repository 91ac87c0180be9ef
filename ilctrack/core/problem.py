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
from ilctrack.core.operators import DenseLifted, SimulatedLifted, lifted_operator, prefers_dense
from ilctrack.core.solve import SolverFailure, SolveStatus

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
        ltv, cache = self._linearisation(u)
        if "G" not in cache:
            cache["G"] = ltv_lifted_operator(ltv, self.representation)
        return cache["G"]

    def _linearisation(self, u: np.ndarray):
        """The LTV model along the nominal trajectory under ``u`` (the last one kept), and
        the cache entry that holds it."""
        u = np.ascontiguousarray(u, dtype=float)
        key = u.tobytes()
        cache = self.__dict__.setdefault("_linearisation_cache", {})
        if cache.get("key") != key:
            with np.errstate(all="ignore"):
                ltv = self.nominal.linearise(u, self.x0)
            finite = [np.isfinite(M).all() for M in (ltv.A, ltv.B, ltv.C, ltv.states)]
            if not all(finite):
                raise SolverFailure(
                    "linearisation of the nominal model",
                    SolveStatus.ERROR,
                    "its trajectory under the current input, or its Jacobians along it, is "
                    "not finite (the model escapes): no G to learn with",
                )
            cache.clear()
            cache.update(key=key, ltv=ltv)
        return cache["ltv"], cache

    def invert_nominal(
        self, u: np.ndarray, e: np.ndarray, *, max_steps: int = 30, rtol: float = 1e-10
    ) -> tuple[np.ndarray, float, int]:
        """:meth:`model_inversion` without the count of linearisations: ``(du, residual,
        steps)``."""
        du, residual, steps, _ = self.model_inversion(u, e, max_steps=max_steps, rtol=rtol)
        return du, residual, steps

    def model_inversion(
        self,
        u: np.ndarray,
        e: np.ndarray,
        *,
        max_steps: int = 30,
        rtol: float = 1e-10,
        relinearise_above: float = 0.5,
    ) -> tuple[np.ndarray, float, int, int]:
        """``du`` with ``y_n(u + du) = y_n(u) + e`` on a nonlinear nominal model ``y_n``:
        the constraint of ILC-QP (paper eq. 45, ``G du = e``) on the model itself rather
        than on its linearisation at ``u``. Newton's method on the model, so no plant trial:
        each step solves ``G s = target - y_n(v)`` by the inverse LTV system of a
        linearisation (O(N nstates^2), whatever the representation) and halves ``s`` until
        the residual's max-norm falls (backtracking).

        Which linearisation: the one along ``u`` (the input just run) first, kept while it
        works (the chord, or simplified Newton, method: each further step costs one
        simulation, not a linearisation, the expensive part), and taken afresh at the
        current iterate ``v`` when a step reduces the residual by less than the factor
        ``relinearise_above`` or needed halving (Newton's own step then: quadratic
        convergence where the chord's is linear). Stops when the residual is at most
        ``rtol`` max|e|, or after ``max_steps``; a step that no halving makes reduce the
        residual, even on a fresh linearisation, is a SolverFailure. For an LTI model the
        first step is exact. Returns ``du`` ``(N, ninputs)``, the residual relative to
        max|e|, the number of Newton steps and of linearisations."""
        m = self.nominal.ninputs
        u = np.asarray(u, dtype=float)
        if self.linearised:  # the first linearisation simulates u anyway: its outputs
            y_u = self._linearisation(u)[0].outputs
        else:
            with np.errstate(all="ignore"):
                y_u = self.nominal.simulate(u, self.x0)[1]
        target = y_u + e
        size = max(float(np.abs(e).max()), np.finfo(float).tiny)
        v, residual = u.copy(), np.asarray(e, dtype=float)
        error = float(np.abs(residual).max())
        steps = linearisations = 0
        step_operator, fresh = None, False
        while steps < max_steps and error > rtol * size:
            if step_operator is None:
                if self.linearised:
                    step_operator = SimulatedLTVLifted(self._linearisation(v)[0])
                    linearisations += 1
                else:
                    step_operator = self.G
                fresh = True
            direction = step_operator.solve(residual.reshape(-1)).reshape(-1, m)
            fraction = 1.0
            while True:
                candidate = v + fraction * direction
                with np.errstate(all="ignore"):
                    trial = target - self.nominal.simulate(candidate, self.x0)[1]
                trial_error = float(np.abs(trial).max())
                if trial_error < error:  # NaN compares False: halve
                    break
                fraction /= 2
                if fraction < 1e-6:
                    break
            if not trial_error < error:
                if not fresh:  # the kept linearisation no longer helps: a fresh one
                    step_operator = None
                    continue
                raise SolverFailure(
                    "nonlinear model inversion",
                    SolveStatus.INACCURATE,
                    f"after {steps} Newton steps no step along the linearisation reduces "
                    f"the model's residual ({error / size:.2e} of max|e_k|)",
                )
            slow = fraction < 1.0 or trial_error > relinearise_above * error
            v, residual, error = candidate, trial, trial_error
            steps += 1
            fresh = False
            if slow and self.linearised:
                step_operator = None
        return v - u, error / size, steps, linearisations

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
        other representation (built once per use). A nonlinear model's G depends on the
        input (:meth:`G_at`): ``G``, its linearisation along the zero input."""
        if self.linearised or self.dense_for(use) == self.dense:
            return self.G
        cache = self.__dict__.setdefault("_operators", {})
        if use not in cache:
            cache[use] = lifted_operator(self.nominal, self.N, self.representation, use)
        return cache[use]

    @property
    def nominal_lifted(self) -> np.ndarray:
        """G_nominal of paper eq. 17 as a dense ``(N noutputs, N ninputs)`` matrix."""
        return self.G.matrix
