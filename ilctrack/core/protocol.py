"""The trial protocol: what a law plans, what a trial measured, what the loop hands back.

The trial loop (:class:`ilctrack.experiment.loop.TrialLoop`) drives every law through it.
A law is built once from a :class:`~ilctrack.core.problem.TrackingProblem` (it sees the
nominal model, never the plant) and then answers three questions, trial after trial:

* :meth:`Controller.start` - what to run in trial 0, and the initial *state*;
* :meth:`Controller.requests` - the extra experiments it needs before its next update,
  given what the ones asked so far measured (model-free ILC's time-reversed trial, then the
  safeguarded step's trial along the direction it measured): round after round, until it
  asks for none. Each :class:`Request` has a ``key``; its measurement comes back under it;
* :meth:`Controller.update` - the pure step from (state, last trial, measurements by key)
  to the next plan, the next state and this update's diagnostics.

A plan is an input ``u`` ``(N, ninputs)`` run open loop, or a :class:`Policy` run closed
loop. The state is plain data (a dict of numbers, arrays and None) so it can be saved and
restored between trials (:func:`save_state`, :func:`load_state`); whatever the law
precomputed (factorisations, gains, cvxpy problems) lives on the object, not in the state.
A law may also define ``artifacts()``: named arrays it made, read after the run.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

State = dict[str, Any]


@runtime_checkable
class Policy(Protocol):
    """A closed-loop policy: the input at step k from what was measured at step k.

    What is measured is the policy's ``measures`` attribute, read by the trial source:
    ``"state"`` (the default when it has none; the paper's MPC) is the full state x_k;
    ``"output"`` is the measured output of x_k, None at k = 0 (output-feedback MPC,
    :mod:`ilctrack.core.observers`). The policy never sees the plant."""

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
    key: str | None = None  # unique within an update; default "<kind>.<index in its round>"


@dataclass(frozen=True)
class Measured:
    """What one experiment measured: the output ``y`` ``(N, noutputs)``; for a closed-loop
    plan also the input ``u`` ``(N, ninputs)`` the policy applied; and, where the source
    knows it (a simulation with measurement noise), the noise-free output ``y_true``."""

    y: np.ndarray
    u: np.ndarray | None = None
    y_true: np.ndarray | None = None


@dataclass(frozen=True)
class Update:
    plan: Plan
    state: State
    diagnostics: Mapping[str, float] = field(default_factory=dict)


class Controller(Protocol):
    max_trials: int  # trials the loop runs at most (trial 0 included)

    def start(self) -> tuple[Plan, State]: ...

    def requests(
        self, state: State, trial: Trial, measured: Mapping[str, np.ndarray]
    ) -> tuple[Request, ...]: ...

    def update(self, state: State, trial: Trial, measured: Mapping[str, np.ndarray]) -> Update: ...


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
    """The state :func:`save_state` wrote, read within MAX_STATE_BYTES (the .npy headers
    are checked before any array is built); UnreadableFile (a ValueError) otherwise."""
    from ilctrack.core.files import read_npz

    out: State = {}
    data = read_npz(path, limit=MAX_STATE_BYTES, what="state file")
    for name, value in data.items():
        tag, key = name.split(":", 1)
        out[key] = None if tag == "none" else value
    return out


# A law's state holds a few trials' arrays: 512 MB is 10^6 samples x 64 signals.
MAX_STATE_BYTES = 512 * 2**20
