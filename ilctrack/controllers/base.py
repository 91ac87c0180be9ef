"""The registry's view of a law (:class:`LawSpec`) and what most laws share.

The protocol a law implements (plans, trials, requests, updates, state) is
:mod:`ilctrack.core.protocol`; this module is the part that knows configs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ilctrack.config.schema import LearningConfig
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

    def requests(self, state: State, trial: Trial, measured) -> tuple[Request, ...]:
        return ()


class StaticController:
    """A controller that runs the same plan every trial (MPC, collocation): no requests,
    no state, no diagnostics."""

    def __init__(self, plan: Plan, max_trials: int) -> None:
        self._plan = plan
        self.max_trials = max_trials

    def start(self) -> tuple[Plan, State]:
        return self._plan, {}

    def requests(self, state: State, trial: Trial, measured) -> tuple[Request, ...]:
        return ()

    def update(self, state: State, trial: Trial, measured) -> Update:
        return Update(self._plan, state)


@dataclass(frozen=True)
class LawDoc:
    """How a law is described to people: ``ilctrack laws``, Table 1, legends, validate."""

    label: str
    summary: str
    equation: str
    model_required: str  # Table 1's "model required"
    plant_access: str  # what it needs of the plant
    validation_note: str = ""  # what validation cannot promise for this law


@dataclass(frozen=True)
class LawSpec:
    """What the registry knows of a controller kind; one per module.

    ``config`` is the law's config model: a :class:`~ilctrack.config.schema.LearningConfig`
    for a law that learns from trial to trial, any other ``ScoredConfig`` for one that runs
    the same plan every trial. ``check`` raises ``ValueError("dotted.field: what is wrong")``
    when the built problem cannot be run by this law (a singular model, a size it cannot
    afford); ``build`` makes the controller. ``closed_loop``: its plans are policies (MPC and
    the laws built on it), which a session of measured CSV trials cannot run.
    ``enforces_limits``: the loop clips its (Q-filtered) plans back into ``input_limits``.
    ``learning_matrix``, for laws with a linear update ``du = L e``, returns L (lifted) so
    that check-contraction can state the law's own iteration operator ``I - G_actual L``;
    ``learns_on(params, problem, plant_model)``, for a law that learns on a system other
    than the plant (the closed loop under MPC), returns what it learns on. ``artifacts``
    reads the named arrays a built controller made (after the run).
    """

    kind: str
    doc: LawDoc
    config: type[ScoredConfig]
    build: Callable[[Any, TrackingProblem], Controller]
    check: Callable[[Any, TrackingProblem], None] = lambda params, problem: None
    closed_loop: bool = False
    enforces_limits: bool = False
    learning_matrix: Callable[[Any, TrackingProblem], np.ndarray] | None = None
    learns_on: Callable[[Any, TrackingProblem, Any], Any] | None = None
    artifacts: Callable[[Controller], dict[str, np.ndarray]] = lambda controller: {}

    @property
    def learning(self) -> bool:
        """Whether the law learns from trial to trial (declared by its config model)."""
        return issubclass(self.config, LearningConfig)

    @property
    def label(self) -> str:
        return self.doc.label

    def label_for(self, params: Any) -> str:
        """The label of this law configured by ``params`` (tables and legends)."""
        return params.describe() or self.doc.label

    def max_trials(self, params: Any) -> int:
        """Trials a run of ``params`` has at most: its updates plus trial 0 for a learning
        law, its ``iterations`` (MPC) or one trial for a static plan."""
        if self.learning:
            return params.max_iterations + 1
        return params.iterations if "iterations" in type(params).model_fields else 1
