"""The registry's view of a law (:class:`LawSpec`) and what most laws share.

The protocol a law implements (plans, trials, requests, updates, state) is
:mod:`ilctrack.core.protocol`; this module is the part that knows configs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ilctrack.core.protocol import Controller, Plan, Request, State, Trial, Update

if TYPE_CHECKING:
    from ilctrack.config.schema import ScoredConfig
    from ilctrack.core.problem import TrackingProblem

class LearningLaw:
    """What most learning laws share: trial 0 runs the configured initial input (``init``:
    collocation or zeros), no extra experiments are requested, and the state starts empty.
    A law sets ``problem``, ``init`` and ``max_trials`` and defines ``update``."""

    problem: TrackingProblem
    init: str
    max_trials: int

    def start(self) -> tuple[Plan, State]:
        from ilctrack.core.collocation import initial_input

        return initial_input(self.problem, self.init), {}

    def requests(self, state: State, trial: Trial) -> tuple[Request, ...]:
        return ()


class StaticController:
    """A controller that runs the same plan every trial (MPC, collocation): no requests,
    no state, no diagnostics."""

    def __init__(self, plan: Plan, max_trials: int) -> None:
        self._plan = plan
        self.max_trials = max_trials

    def start(self) -> tuple[Plan, State]:
        return self._plan, {}

    def requests(self, state: State, trial: Trial) -> tuple[Request, ...]:
        return ()

    def update(self, state: State, trial: Trial, measured: tuple[np.ndarray, ...]) -> Update:
        return Update(self._plan, state)


@dataclass(frozen=True)
class LawSpec:
    """What the registry knows of a controller kind; one per module.

    ``check`` raises ``ValueError("dotted.field: what is wrong")`` when the built problem
    cannot be run by this law (a singular model, a size it cannot afford); ``build``
    makes the controller. ``learning_matrix``, for laws with a linear update
    ``du = L e``, returns L (lifted) so that check-contraction can state the law's own
    iteration operator ``I - G_actual L``.
    """

    kind: str
    label: str
    summary: str
    equation: str
    model_required: str  # Table 1's "model required"
    plant_access: str  # what it needs of the plant
    config: type[ScoredConfig]
    build: Callable[[Any, TrackingProblem], Controller]
    check: Callable[[Any, TrackingProblem], None] = lambda params, problem: None
    learning: bool = True
    learning_matrix: Callable[[Any, TrackingProblem], np.ndarray] | None = None
    # what check-contraction judges when ``learning_matrix`` is None (criterion.contraction):
    # ``inverts_nominal`` for a law whose L is G_nominal^{-1} (ILC-QP, eq. 45), whose
    # operator is the paper's eq. 47 itself (computed without the inverse); otherwise
    # ``no_linear_update`` says why the law has no linear L (model-free, constrained)
    inverts_nominal: bool = False
    no_linear_update: str = ""
    # for a law whose L is a time-invariant filter, ``learning_filter(params, problem)``
    # returns its taps ``(ntaps, ninputs, noutputs)`` and lead (du[t] = sum_j taps[j]
    # e[t + lead - j]): check-contraction then states the frequency-domain criterion
    learning_filter: Callable[[Any, TrackingProblem], tuple[np.ndarray, int]] | None = None
    # for a law whose update also feeds back the input, du = L e - F u (norm-optimal ILC
    # with an input cost), ``input_matrix(params, problem)`` returns F (None when it is 0)
    input_matrix: Callable[[Any, TrackingProblem], np.ndarray | None] | None = None
    artifacts: Callable[[Controller], dict[str, np.ndarray]] = lambda controller: {}
    validation_note: str = ""  # what validation cannot promise for this law, shown by validate
    # its plans are closed-loop policies (MPC and the laws built on it): a learning
    # session from measured CSV trials cannot run them
    closed_loop: bool = False
    # for a law that learns on a system other than the plant (mpc_ilc: the closed loop
    # under MPC), ``learns_on(params, problem, plant_model)`` returns what it learns on
    # (``actual``, the nominal ``problem``, and the inner law's ``spec`` and ``params``),
    # for check-contraction
    learns_on: Callable[[Any, TrackingProblem, Any], Any] | None = None
    # the label of one configured instance, where the kind alone does not say enough
    # ("MPC + ILC-NO", "MPC (output feedback)"); default ``label``
    describe: Callable[[Any], str] | None = None
    # a closed-loop law whose policy measures the plant's full state (full-state MPC):
    # the plant must have the nominal model's states
    measures_state: Callable[[Any], bool] | None = None

    def label_for(self, params: Any) -> str:
        """The label of this law configured by ``params`` (tables and legends)."""
        return self.label if self.describe is None else self.describe(params)

    def max_trials(self, params: Any) -> int:
        if hasattr(params, "max_iterations"):
            return params.max_iterations + 1
        return getattr(params, "iterations", 1)


