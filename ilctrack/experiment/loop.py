"""The trial loop, once, as ask/tell: every way of running trials drives it.

:class:`TrialLoop` says what to run next (:meth:`~TrialLoop.ask`) and is told what was
measured (:meth:`~TrialLoop.tell`), each measurement paired with the request it answers by
its key. It holds everything that must be the same however trials are run: the stopping
rules, the law's update (with the Q-filter and learning gain of
:class:`~ilctrack.core.filters.Robust`), the check that a planned input is finite and, for a
machine, within ``input_limits``, and the history of trials. Three drivers use it:

* ``ilctrack run`` and :func:`ilctrack.run`: :func:`drive` with a trial source (the
  simulated plant, or any object with the :class:`~ilctrack.experiment.sources.TrialSource`
  protocol);
* ``ilctrack learn``: one :meth:`tell` per measured CSV file, the loop saved between
  processes with :meth:`snapshot` and :meth:`restore`;
* :class:`ilctrack.Session`: the same, in process, for a lab's own Python driver.

One trial loop, step by step (k counts trials, trial 0 is the law's ``start``)::

    plan_0, state = law.start()
    for k = 0, 1, ...:
        run plan_k                             -> trial k (u_k, y_k, e_k = r - y_k)
        stop if the stopping rules say so (converged, diverged, max trials)
        measured = {}
        while (round := law.requests(state, trial_k, measured)):   # any number of rounds
            run every request of the round     -> measured[request.key] = y
        plan_{k+1}, state = law.update(state, trial_k, measured)
        refuse a non-finite plan; clip or hold an out-of-limit one (limit_action)

Nothing here knows a config or a law kind: the loop takes a law (the protocol of
:mod:`ilctrack.core.protocol`) and plain settings.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ilctrack.core.protocol import (
    Controller,
    Measured,
    Plan,
    Policy,
    Request,
    State,
    Trial,
    Update,
)
from ilctrack.core.signals import NormKind, error_norm
from ilctrack.core.solve import SolverFailure
from ilctrack.experiment.stopping import RunStatus, stop_status

TRIAL = "trial"  # the key and kind of a learning trial (requests have their own)


@dataclass(frozen=True)
class StopRules:
    """When a run ends (the rule is :func:`~ilctrack.experiment.stopping.stop_status`). A
    law that ``learns`` stops when ``norm(e) < tolerance`` (converged), when the error is
    not finite or exceeds ``divergence_factor`` times the first trial's, or when it rose at
    each of ``growth_window`` consecutive trials and stands above the first trial's
    (diverged). A controller that does not learn runs every planned trial and ends
    ``completed``: its error is reported, never judged."""

    norm: NormKind
    tolerance: float
    learns: bool
    divergence_factor: float | None = None
    growth_window: int = 0


@dataclass(frozen=True)
class Ask:
    """One experiment the loop wants run: the plan (an input ``(N, ninputs)`` run open
    loop, or a :class:`~ilctrack.core.protocol.Policy` run closed loop), the key its
    measurement is told back under, what it is (``trial`` or a request's kind) and the
    trial it belongs to."""

    key: str
    kind: str
    trial: int
    plan: Plan

    @property
    def is_trial(self) -> bool:
        return self.kind == TRIAL


class LoopError(ValueError):
    """A measurement the loop cannot take (a key it did not ask for, a wrong shape);
    ``str()`` is one line."""


@dataclass
class History:
    """Every trial the loop recorded: ``inputs`` and ``outputs`` (only the first and the
    latest when not ``keep_all``), the error norm of every trial, the noise-free error norm
    where the source knows the noise-free output, and one value per update of every
    diagnostic."""

    keep_all: bool = True
    inputs: list[np.ndarray] = field(default_factory=list)
    outputs: list[np.ndarray] = field(default_factory=list)
    errors: list[float] = field(default_factory=list)
    noise_free: list[float] = field(default_factory=list)
    plant_trials_at: list[int] = field(default_factory=list)  # experiments run, after each trial
    diagnostics: dict[str, list[float]] = field(default_factory=dict)

    def kept(self) -> tuple[int, ...] | None:
        """Which trials ``inputs`` and ``outputs`` hold: None for every one."""
        if self.keep_all:
            return None
        K = len(self.errors)
        return tuple(range(K)) if K <= 2 else (0, K - 1)


class TrialLoop:
    """The trial loop of one run, asked and told (see the module docstring).

    ``limits`` ``(low, high)`` and ``limit_action`` say what happens to a planned input
    outside them: ``pass`` runs it as planned (a simulation; the run reports it), ``clip``
    clips it (with a warning in :attr:`warnings`), ``hold`` issues nothing and waits
    (:attr:`held` says why) until :meth:`release` says how to go on. A planned input that
    is not finite is never issued: the run ends ``diverged``.
    """

    def __init__(
        self,
        law: Controller,
        reference: np.ndarray,
        rules: StopRules,
        *,
        max_trials: int,
        limits: tuple[float, float] | None = None,
        limit_action: str = "pass",
        keep_all: bool = True,
    ) -> None:
        if limit_action not in ("pass", "clip", "hold"):
            raise ValueError(f"limit_action: pass, clip or hold, got {limit_action!r}")
        self.law = law
        self.reference = reference
        self.rules = rules
        self.max_trials = max_trials
        self.limits = limits
        self.limit_action = limit_action
        self.history = History(keep_all=keep_all)
        self.status: RunStatus | None = None
        self.message = ""
        self.solver_status: str | None = None
        self.warnings: list[str] = []
        self.held: str | None = None  # why the next plan is held back (limit_action hold)
        self.told = 0  # measurements taken, every kind counted (plant trials)
        self.on_trial: Callable[[int, float], None] | None = None  # (trial, error norm)
        # where the loop stands
        self._k = 0
        self._trial: Trial | None = None
        self._measured: dict[str, np.ndarray] = {}
        self._pending: dict[str, Ask] = {}
        self._held_update: tuple[Plan, State, Mapping[str, float]] | None = None
        plan, self._state = law.start()
        self._plan_next(plan, None, {})

    # ------------------------------------------------------------------ asking
    @property
    def done(self) -> bool:
        return self.status is not None

    @property
    def trial(self) -> int:
        """The index of the trial being run or learned from."""
        return self._k

    def ask(self) -> tuple[Ask, ...]:
        """What to run next, in any order: one trial, or a round of requests. Empty when
        the run is done or a plan is held (:attr:`held`)."""
        if self.done or self.held is not None:
            return ()
        return tuple(self._pending.values())

    def tell(self, measured: Mapping[str, Measured | np.ndarray]) -> None:
        """Hand back what was measured, by the key of the :class:`Ask` it answers. A
        round may be told in parts; the loop moves on when every one is in."""
        if self.done:
            raise LoopError(f"the run is over ({self.status}): nothing is waiting")
        if self.held is not None:
            raise LoopError(f"nothing is waiting: the next input is held back ({self.held})")
        unknown = [key for key in measured if key not in self._pending]
        if unknown:
            raise LoopError(
                f"not asked for: {', '.join(unknown)}; waiting for {', '.join(self._pending)}"
            )
        taken = {key: self._checked(key, value) for key, value in measured.items()}
        for key, value in taken.items():
            ask = self._pending.pop(key)
            self.told += 1
            if ask.is_trial:
                self._record_trial(ask, value)
            else:
                self._measured[key] = value.y
        if not self.done and not self._pending:
            self._next_round()

    def _checked(self, key: str, value: Measured | np.ndarray) -> Measured:
        value = value if isinstance(value, Measured) else Measured(y=np.asarray(value))
        N, p = self.reference.shape
        y = np.asarray(value.y, dtype=float)
        if y.shape != (N, p):
            raise LoopError(f"{key}: measured y has shape {y.shape}, expected ({N}, {p})")
        ask = self._pending[key]
        if isinstance(ask.plan, Policy) and value.u is None:
            raise LoopError(f"{key}: a closed-loop trial is told with the input it applied (u)")
        return Measured(y=y, u=value.u, y_true=value.y_true)

    # ------------------------------------------------------------------ the loop
    def _record_trial(self, ask: Ask, measured: Measured) -> None:
        u = measured.u if measured.u is not None else ask.plan
        u = np.asarray(u, dtype=float)
        y = measured.y
        history = self.history
        if measured.y_true is not None:
            history.noise_free.append(error_norm(self.reference - measured.y_true, self.rules.norm))
        if not history.keep_all and len(history.inputs) == 2:  # keep the first and the latest
            history.inputs.pop()
            history.outputs.pop()
        history.inputs.append(u)
        history.outputs.append(y)
        size = error_norm(self.reference - y, self.rules.norm)
        history.errors.append(size)
        history.plant_trials_at.append(self.told)
        if self.on_trial is not None:
            self.on_trial(len(history.errors) - 1, size)
        self._trial = Trial(u=u, y=y, e=self.reference - y)
        self._measured = {}
        status = self._judge(size)
        if status is None and self._k == self.max_trials - 1:
            status = RunStatus.MAX_ITERATIONS if self.rules.learns else RunStatus.COMPLETED
        if status is not None:
            self._stop(status)

    def _judge(self, size: float) -> RunStatus | None:
        """The stopping rule (:func:`~ilctrack.experiment.stopping.stop_status`) on the
        error norms so far, the trial just recorded (``size``) last."""
        rules = self.rules
        status, message = stop_status(
            self.history.errors,
            tolerance=rules.tolerance,
            divergence_factor=rules.divergence_factor,
            growth_window=rules.growth_window,
            learns=rules.learns,
        )
        if status is not None:
            self.message = message
        return status

    def _stop(self, status: RunStatus, message: str | None = None) -> None:
        self.status = status
        if message is not None:
            self.message = message
        self._pending = {}

    def _next_round(self) -> None:
        """The law's next round of requests, or (with none left) its update."""
        assert self._trial is not None
        try:
            requests = self.law.requests(self._state, self._trial, dict(self._measured))
            if requests:
                self._pending = self._keyed(requests)
                return
            update = self.law.update(self._state, self._trial, dict(self._measured))
        except SolverFailure as failure:
            # nothing from the failed solve is used: the trials so far are kept
            self.fail(failure)
            return
        self._k += 1
        self._plan_next(update.plan, update.state, update.diagnostics)

    def _keyed(self, requests: tuple[Request, ...]) -> dict[str, Ask]:
        out: dict[str, Ask] = {}
        for j, request in enumerate(requests):
            key = request_key(request, j)
            if key in out or key in self._measured or key == TRIAL:
                raise ValueError(f"the law asked twice for the experiment {key!r}")
            out[key] = Ask(key, request.kind, self._k, request.u)
        return out

    def _plan_next(self, plan: Plan, state: State | None, diagnostics: Mapping[str, float]):
        """Check the next trial's plan and ask for it (or hold it back)."""
        if not isinstance(plan, Policy):
            plan = np.asarray(plan, dtype=float)
            if not np.all(np.isfinite(plan)):
                self._record_update(state, diagnostics)
                self._stop(
                    RunStatus.DIVERGED,
                    f"update {self._k} planned an input that is not finite: not run",
                )
                return
            worst = self._excess(plan)
            if worst > 0 and self.limit_action == "hold":
                self.held = (
                    f"the next input leaves input_limits [{self.limits[0]:g}, "
                    f"{self.limits[1]:g}] by up to {worst:.3g}"
                )
                self._held_update = (plan, state, diagnostics)
                return
            if worst > 0 and self.limit_action == "clip":
                self.warnings.append(
                    f"trial {self._k}: the planned input left input_limits [{self.limits[0]:g}, "
                    f"{self.limits[1]:g}] by up to {worst:.3g}; it was clipped"
                )
                plan = np.clip(plan, *self.limits)
        self._record_update(state, diagnostics)
        self._pending = {TRIAL: Ask(TRIAL, TRIAL, self._k, plan)}

    def _record_update(self, state: State | None, diagnostics: Mapping[str, float]) -> None:
        if state is not None:
            self._state = state
        for name, value in diagnostics.items():
            self.history.diagnostics.setdefault(name, []).append(float(value))

    def _excess(self, u: np.ndarray) -> float:
        if self.limits is None or u.size == 0:
            return 0.0
        low, high = self.limits
        return float(max(low - u.min(), u.max() - high, 0.0))

    def fail(self, failure: SolverFailure) -> None:
        """End the run ``solver_failed``: a solve of the law's failed while a plan ran."""
        self.solver_status = failure.status.value
        self._stop(RunStatus.SOLVER_FAILED, str(failure))

    # ------------------------------------------------------------------ going on
    def release(self, *, action: str, limits: tuple[float, float] | None = None) -> None:
        """Go on from a held plan: ``clip`` it to the limits (``limits`` replaces them
        first, when given), or ``run`` it as planned (only when it now fits)."""
        if self._held_update is None:
            raise LoopError("no input is held back")
        plan, state, diagnostics = self._held_update
        if limits is not None:
            self.limits = limits
        worst = self._excess(plan)
        if action == "clip":
            if worst > 0:
                self.warnings.append(
                    f"trial {self._k}: the planned input left input_limits "
                    f"[{self.limits[0]:g}, {self.limits[1]:g}] by up to {worst:.3g}; "
                    "it was clipped"
                )
                plan = np.clip(plan, *self.limits)
        elif worst > 0:
            raise LoopError(
                f"the held input still leaves input_limits [{self.limits[0]:g}, "
                f"{self.limits[1]:g}] by up to {worst:.3g}"
            )
        self.held, self._held_update = None, None
        self._record_update(state, diagnostics)
        self._pending = {TRIAL: Ask(TRIAL, TRIAL, self._k, plan)}

    def go_on(self, extra_trials: int) -> None:
        """Run ``extra_trials`` more after the run stopped converged, diverged or at its
        trial limit (a person's explicit choice; the caller records it)."""
        if self.status not in (
            RunStatus.CONVERGED,
            RunStatus.DIVERGED,
            RunStatus.MAX_ITERATIONS,
        ):
            raise LoopError(f"the run cannot go on from {self.status}")
        if self._trial is None or not np.all(np.isfinite(self._trial.y)):
            raise LoopError("the run cannot go on: the last trial is not finite")
        self.max_trials = self._k + 1 + extra_trials
        self.status, self.message = None, ""
        self._next_round()

    # ------------------------------------------------------------------ saving
    def snapshot(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """Where the loop stands, as JSON-able data and named arrays (the law's state is
        plain data, :func:`~ilctrack.core.protocol.save_state`'s layout). Plans that are
        policies cannot be saved: a loop of a closed-loop law lives in one process."""
        arrays: dict[str, np.ndarray] = {}
        for key, value in self._state.items():
            arrays[f"state:{key}" if value is not None else f"none:{key}"] = (
                np.zeros(0) if value is None else np.asarray(value, dtype=float)
            )
        pending = []
        for ask in self._pending.values():
            if isinstance(ask.plan, Policy):
                raise ValueError("a closed-loop plan cannot be saved")
            arrays[f"plan:{ask.key}"] = ask.plan
            pending.append({"key": ask.key, "kind": ask.kind})
        for key, y in self._measured.items():
            arrays[f"measured:{key}"] = y
        if self._trial is not None:
            arrays["trial:u"], arrays["trial:y"] = self._trial.u, self._trial.y
        if self._held_update is not None:
            plan, state, diagnostics = self._held_update
            arrays["held:plan"] = plan
            for key, value in (state or {}).items():
                arrays[f"held_state:{key}" if value is not None else f"held_none:{key}"] = (
                    np.zeros(0) if value is None else np.asarray(value, dtype=float)
                )
        meta = {
            "k": self._k,
            "max_trials": self.max_trials,
            "status": None if self.status is None else self.status.value,
            "message": self.message,
            "solver_status": self.solver_status,
            "held": self.held,
            "held_diagnostics": (
                None
                if self._held_update is None
                else dict(
                    zip(
                        self._held_update[2],
                        _json_numbers(self._held_update[2].values()),
                        strict=True,
                    )
                )
            ),
            "held_has_state": self._held_update is not None and self._held_update[1] is not None,
            "limits": None if self.limits is None else list(self.limits),
            "limit_action": self.limit_action,
            "errors": _json_numbers(self.history.errors),
            "noise_free": _json_numbers(self.history.noise_free),
            "plant_trials_at": list(self.history.plant_trials_at),
            "diagnostics": {k: _json_numbers(v) for k, v in self.history.diagnostics.items()},
            "pending": pending,
            "warnings": list(self.warnings),
            "told": self.told,
        }
        return meta, arrays

    @classmethod
    def restore(
        cls,
        law: Controller,
        reference: np.ndarray,
        rules: StopRules,
        meta: Mapping[str, Any],
        arrays: Mapping[str, np.ndarray],
    ) -> TrialLoop:
        """The loop :meth:`snapshot` saved, around ``law`` (built again from the same
        config). Trials before the last are not kept in memory: ``history`` holds the
        error norms of every trial and the last trial only."""
        loop = cls.__new__(cls)
        loop.law, loop.reference, loop.rules = law, reference, rules
        loop.max_trials = int(meta["max_trials"])
        limits = meta["limits"]
        loop.limits = None if limits is None else (float(limits[0]), float(limits[1]))
        loop.limit_action = str(meta["limit_action"])
        loop.history = History(keep_all=False)
        loop.history.errors = [float(x) for x in meta["errors"]]
        loop.history.noise_free = [float(x) for x in meta["noise_free"]]
        loop.history.plant_trials_at = [int(x) for x in meta.get("plant_trials_at", [])]
        loop.history.diagnostics = {
            str(k): [float(x) for x in v] for k, v in meta["diagnostics"].items()
        }
        loop.status = None if meta["status"] is None else RunStatus(meta["status"])
        loop.message = str(meta["message"])
        loop.solver_status = meta["solver_status"]
        loop.warnings = [str(w) for w in meta["warnings"]]
        loop.told = int(meta["told"])
        loop.on_trial = None
        loop.held = meta["held"]
        loop._k = int(meta["k"])
        loop._state = _state_from(arrays, "state", "none")
        loop._measured = {
            name.split(":", 1)[1]: np.array(a)
            for name, a in arrays.items()
            if name.startswith("measured:")
        }
        loop._trial = None
        if "trial:u" in arrays:
            u, y = np.array(arrays["trial:u"]), np.array(arrays["trial:y"])
            loop._trial = Trial(u=u, y=y, e=reference - y)
            loop.history.inputs, loop.history.outputs = [u], [y]
        loop._pending = {
            item["key"]: Ask(
                item["key"], item["kind"], loop._k, np.array(arrays[f"plan:{item['key']}"])
            )
            for item in meta["pending"]
        }
        loop._held_update = None
        if loop.held is not None:
            state = (
                _state_from(arrays, "held_state", "held_none") if meta["held_has_state"] else None
            )
            loop._held_update = (
                np.array(arrays["held:plan"]),
                state,
                {k: float(v) for k, v in (meta["held_diagnostics"] or {}).items()},
            )
        return loop


def _json_numbers(values) -> list[float | str]:
    """Numbers for strict JSON: a non-finite one as its name ("inf", "nan"), which
    ``float()`` reads back."""
    return [float(v) if math.isfinite(v) else str(float(v)) for v in values]


def _state_from(arrays: Mapping[str, np.ndarray], value_tag: str, none_tag: str) -> State:
    state: State = {}
    for name, array in arrays.items():
        tag, _, key = name.partition(":")
        if tag == value_tag:
            state[key] = np.array(array)
        elif tag == none_tag:
            state[key] = None
    return state


def request_key(request: Request, index: int) -> str:
    """The key a request's measurement is told under: its own, or ``<kind>.<index>``."""
    return request.key if request.key is not None else f"{request.kind}.{index}"


def one_update(
    law: Controller, state: State, trial: Trial, run: Callable[[Plan], np.ndarray]
) -> Update:
    """One update of ``law`` after ``trial``: every round of its requests run by ``run``
    (a plan to its measured y), then its update (no filter, no stopping rule: the bare law,
    for tests and tools that study one step)."""
    measured: dict[str, np.ndarray] = {}
    while requests := law.requests(state, trial, dict(measured)):
        for j, request in enumerate(requests):
            measured[request_key(request, j)] = run(request.u)
    return law.update(state, trial, measured)


def run_plan(source, plan: Plan, N: int) -> Measured:
    """Run one plan on a trial source: open loop for an input, closed loop for a policy."""
    if isinstance(plan, Policy):
        u, y = source.run_closed_loop(plan, N)
    else:
        u, y = None, source.run(plan)
    return Measured(y=y, u=u, y_true=getattr(source, "last_noise_free", None))


def drive(loop: TrialLoop, source) -> TrialLoop:
    """Run the loop to its end on ``source`` (a trial source): ask, run, tell. A policy
    whose solve fails during a trial (an MPC step) ends the run ``solver_failed``, with the
    trials before it kept."""
    N = loop.reference.shape[0]
    while asks := loop.ask():
        try:
            measured = {ask.key: run_plan(source, ask.plan, N) for ask in asks}
        except SolverFailure as failure:
            loop.fail(failure)
            break
        loop.tell(measured)
    return loop
