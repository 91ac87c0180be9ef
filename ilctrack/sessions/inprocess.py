"""A learning session in process: a machine driven from Python asks and tells.

    session = ilctrack.Session(cfg)          # the nominal model, the reference, the law
    while not session.done:
        ask = session.ask()                  # what to run: ask.plan (N, ninputs), ask.kind
        y = my_machine.run(ask.plan)         # (N, noutputs), the repo's signal convention
        session.tell(y)                      # the answer to that ask
    result = session.result()                # a RunResult, as ilctrack.run returns

The session runs the one trial loop (:class:`~ilctrack.experiment.loop.TrialLoop`) that
``ilctrack run`` and ``ilctrack learn`` run, so its stopping rules, Q-filter, learning gain
and input checks are theirs. No plant is simulated: the config's ``plant`` is not needed.
A closed-loop law (MPC, mpc_ilc) asks for a policy (``ask.plan(k, measurement)`` gives
the input at step k); tell it the input it applied too: ``session.tell(y, u=u)``.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from ilctrack.core.protocol import Measured
from ilctrack.experiment.build import build_experiment
from ilctrack.experiment.loop import Ask, LoopError
from ilctrack.experiment.runner import RunResult, law_loop, result_of

if TYPE_CHECKING:
    from ilctrack.config.experiment import ExperimentConfig


class Session:
    """A learning session driven from Python (see the module docstring).

    ``limit_action``: what to do with a planned input outside ``input_limits``: ``hold``
    (the default: nothing is asked until :meth:`release` says how to go on), ``clip``, or
    ``pass`` (run it as planned: a simulated machine only)."""

    def __init__(self, config: ExperimentConfig, *, limit_action: str = "hold") -> None:
        self.config = config
        self._start = time.perf_counter()
        self._experiment = build_experiment(config)
        self._loop = law_loop(self._experiment, config.controller, limit_action=limit_action)

    @property
    def done(self) -> bool:
        """True once the run has stopped (converged, diverged, ...): :attr:`status` says."""
        return self._loop.done

    @property
    def status(self) -> str | None:
        return None if self._loop.status is None else self._loop.status.value

    @property
    def message(self) -> str:
        return self._loop.message

    @property
    def held(self) -> str | None:
        """Why the next input is held back at the limits (None when it is not)."""
        return self._loop.held

    @property
    def errors(self) -> list[float]:
        """The error norm of every trial told so far."""
        return list(self._loop.history.errors)

    def ask(self) -> Ask | None:
        """The next experiment to run (None when done or held)."""
        asks = self._loop.ask()
        return asks[0] if asks else None

    def tell(self, y, *, key: str | None = None, u=None, y_true=None) -> None:
        """The measured output ``y`` ``(N, noutputs)`` of the experiment last asked
        (``key`` names another one of the same round); ``u``: the input a closed-loop
        trial applied."""
        asks = self._loop.ask()
        if not asks:
            raise LoopError(self.held or f"nothing is waiting: the run is {self.status}")
        if key is None:
            key = asks[0].key
        measured = Measured(
            y=np.asarray(y, dtype=float),
            u=None if u is None else np.asarray(u, dtype=float),
            y_true=None if y_true is None else np.asarray(y_true, dtype=float),
        )
        self._loop.tell({key: measured})

    def release(self, *, action: str, limits: tuple[float, float] | None = None) -> None:
        """Go on from a held input: ``clip`` it (to ``limits``, when given, which replace
        the config's), or ``run`` it when new ``limits`` admit it."""
        self._loop.release(action=action, limits=limits)

    def go_on(self, extra_trials: int) -> None:
        """Run ``extra_trials`` more after the run stopped (an explicit choice)."""
        self._loop.go_on(extra_trials)

    def result(self) -> RunResult:
        """Every trial so far as a :class:`RunResult` (``plant_trials``: every experiment
        told). A session that has not stopped reports ``max_iterations``."""
        return result_of(
            self.config,
            self._experiment,
            self._loop,
            plant_trials=self._loop.told,
            wall_time_s=time.perf_counter() - self._start,
            artifacts=self._experiment.spec.artifacts(self._loop.law),
        )
