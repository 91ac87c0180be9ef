"""The seam every controller plugs into: a specification for the registry, and the
protocol the generic trial loop (:func:`ilctrack.runner.run_experiment`) drives.

A controller is built once from a :class:`~ilctrack.problem.TrackingProblem` (it sees the
nominal model, never the plant) and then answers three questions, trial after trial:

* :meth:`Controller.start` - what to run in trial 0, and the initial *state*;
* :meth:`Controller.requests` - which extra experiments it needs before its next update
  (model-free ILC's time-reversed trial); the loop runs them through the trial source;
* optionally ``follow_up(state, trial, measured)`` - experiments that depend on what the
  first requests measured (the safeguarded model-free step measures G h along the
  direction h it just measured); they are run and appended to ``measured``;
* :meth:`Controller.update` - the pure step from (state, last trial, measured requests) to
  the next plan, the next state and this update's diagnostics.

A plan is an input ``u`` ``(N, ninputs)`` run open loop, or a :class:`Policy` run closed
loop. The state is plain data (a dict of numbers, arrays and None) so it can be saved and
restored between trials (:func:`save_state`, :func:`load_state`); whatever the controller
precomputed (factorisations, gains, cvxpy problems) lives on the object, not in the state.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from ilctrack.problem import TrackingProblem
    from ilctrack.schema import ScoredConfig

State = dict[str, Any]


@runtime_checkable
class Policy(Protocol):
    """A closed-loop policy: the input at step k from what was measured at step k.

    What is measured is the policy's ``measures`` attribute, read by the trial source:
    ``"state"`` (the default when it has none; the paper's MPC) is the full state x_k;
    ``"output"`` is the measured output of x_k, None at k = 0 (output-feedback MPC,
    :mod:`ilctrack.observers`). The policy never sees the plant."""

    def reset(self) -> None: ...

    def __call__(self, k: int, measurement: np.ndarray | None) -> np.ndarray: ...


Plan = np.ndarray | Policy


@dataclass(frozen=True)
class Trial:
    """One trial as measured: input ``u`` ``(N, ninputs)``, output ``y`` ``(N, noutputs)``,
    tracking error ``e = r - y``."""

    u: np.ndarray
    y: np.ndarray
    e: np.ndarray


@dataclass(frozen=True)
class Request:
    """An extra experiment a law asks for: run the plan ``u`` and hand back ``y``.

    ``u`` is an input ``(N, ninputs)`` run open loop, or (for a law that learns around a
    feedback loop, ``mpc_ilc``) a :class:`Policy` run closed loop. ``kind`` names what
    the experiment is, for a person running it on a machine (``time_reversed_error``,
    ``zero_input``)."""

    kind: str
    u: Plan


@dataclass(frozen=True)
class Update:
    plan: Plan
    state: State
    diagnostics: Mapping[str, float] = field(default_factory=dict)


class Controller(Protocol):
    max_trials: int  # trials the loop runs at most (trial 0 included)

    def start(self) -> tuple[Plan, State]: ...

    def requests(self, state: State, trial: Trial) -> tuple[Request, ...]: ...

    def update(self, state: State, trial: Trial, measured: tuple[np.ndarray, ...]) -> Update: ...


class LearningLaw:
    """What most learning laws share: trial 0 runs the configured initial input (``init``:
    collocation or zeros), no extra experiments are requested, and the state starts empty.
    A law sets ``problem``, ``init`` and ``max_trials`` and defines ``update``."""

    problem: TrackingProblem
    init: str
    max_trials: int

    def start(self) -> tuple[Plan, State]:
        from ilctrack.controllers.collocation import initial_input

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


def save_state(path: Path, state: State) -> None:
    """Write a law's state to ``path`` (npz; None is stored as an empty object-free flag)."""
    arrays = {}
    for key, value in state.items():
        if value is None:
            arrays[f"none:{key}"] = np.zeros(0)
        else:
            arrays[f"value:{key}"] = np.asarray(value, dtype=float)
    np.savez(path, **arrays)


def load_state(path: Path) -> State:
    """The state :func:`save_state` wrote."""
    out: State = {}
    with np.load(path, allow_pickle=False) as data:
        for name in data.files:
            tag, key = name.split(":", 1)
            out[key] = None if tag == "none" else np.array(data[name])
    return out
