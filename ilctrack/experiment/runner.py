"""Run an experiment: the trial loop (:mod:`ilctrack.experiment.loop`) on a trial source,
into a frozen :class:`RunResult` holding every trial.

:func:`law_loop` builds the loop of a config (the law with its Q-filter and learning gain,
the stopping rules, the limits); ``ilctrack run``, ``ilctrack learn`` and
:class:`ilctrack.Session` all start from it, so a law option holds in each the same way.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ilctrack.core.filters import robust
from ilctrack.experiment.build import Experiment, build_experiment
from ilctrack.experiment.loop import RunStatus, StopRules, TrialLoop, drive
from ilctrack.experiment.plant import SimulatedPlant
from ilctrack.experiment.sources import TrialSource

if TYPE_CHECKING:
    from ilctrack.config.experiment import ExperimentConfig

__all__ = [
    "OnTrial",
    "RunResult",
    "RunStatus",
    "law_loop",
    "law_of",
    "result_of",
    "run_experiment",
    "stop_rules",
]

OnTrial = Callable[[int, float], None]


@dataclass(frozen=True)
class RunResult:
    """Every trial of one run. ``inputs`` ``(K, N, ninputs)``, ``outputs`` ``(K, N, noutputs)``
    (see :mod:`ilctrack.core.signals`), ``error_history[k]`` the configured norm of trial k's
    error. ``diagnostics[name]`` holds one value per update (a law's step sizes,
    residuals, ...); ``artifacts`` holds named arrays a controller made (collocation's
    planned path, ``planned_y``; mpc_ilc's learned ``feedforward`` of the last trial).
    ``trials_kept`` says which trials ``inputs`` and ``outputs`` hold: None for every
    trial; for long runs (past ``ilctrack.experiment.build.FULL_HISTORY_BYTES``) only the first and
    the last, ``(0, K - 1)``, while ``error_history`` always has every trial."""

    config: ExperimentConfig
    status: RunStatus
    reference: np.ndarray
    inputs: np.ndarray
    outputs: np.ndarray
    error_history: list[float]
    plant_trials: int
    wall_time_s: float
    message: str = ""
    solver_status: str | None = None  # how the failed solve ended, when status is solver_failed
    diagnostics: dict[str, list[float]] = field(default_factory=dict)
    artifacts: dict[str, np.ndarray] = field(default_factory=dict)
    # norm of r - y_true per trial, y_true the output without measurement noise (noisy
    # sources only: a source exposing ``last_noise_free``); None otherwise
    noise_free_error_history: list[float] | None = None
    trials_kept: tuple[int, ...] | None = None

    @property
    def converged(self) -> bool:
        return self.status == RunStatus.CONVERGED

    @property
    def iterations(self) -> int | None:
        """Learning updates until norm(e) < tolerance (trial index); None if never."""
        return len(self.error_history) - 1 if self.converged else None

    @property
    def dt(self) -> float:
        return self.config.dt

    @property
    def t_u(self) -> np.ndarray:
        """Times ``(N,)`` at which each input sample starts: 0, dt, ..., (N-1) dt."""
        return self.dt * np.arange(self.reference.shape[0])

    @property
    def t_y(self) -> np.ndarray:
        """Times ``(N,)`` of the output and reference samples: dt, 2 dt, ..., N dt."""
        return self.dt * np.arange(1, self.reference.shape[0] + 1)

    @property
    def planned_outputs(self) -> np.ndarray | None:
        return self.artifacts.get("planned_y")

    @property
    def step_sizes(self) -> list[float]:
        return self.diagnostics.get("step_size", [])

    def plot(self) -> dict:
        """The run's figures (matplotlib), by name: ``path``, ``error``, ``inputs``."""
        from ilctrack.plots.runs import plot_run

        return plot_run(self)

    def to_dataframe(self):
        """One row per trial and sample: trial, t, u..., y..., r... (needs pandas:
        ``pip install ilctrack[pandas]``)."""
        from ilctrack.results.tables import run_dataframe

        return run_dataframe(self)


def stop_rules(experiment: Experiment, params) -> StopRules:
    """The stopping rules of a configured law (its loop settings; none for a static one)."""
    learns = experiment.spec.learning
    return StopRules(
        norm=params.norm,
        tolerance=params.tolerance,
        learns=learns,
        divergence_factor=params.divergence_factor if learns else None,
        growth_window=params.growth_window if learns else 0,
    )


def law_of(experiment: Experiment, params):
    """The law of ``params`` (the config's controller section) built on ``experiment`` (it
    may raise :class:`~ilctrack.core.solve.SolverFailure`) and, when it learns, wrapped in
    its Q-filter and learning gain; a law that enforces the input limits
    (``enforces_limits``) gets its filtered plans clipped back into them."""
    spec, problem = experiment.spec, experiment.problem
    law = spec.build(params, problem)
    if spec.learning:  # Q-filter and learning gain (ilctrack.core.filters)
        limits = problem.input_limits if spec.enforces_limits else None
        law = robust(law, params, problem.dt, limits)
    return law


def law_loop(experiment: Experiment, params, *, limit_action: str = "pass") -> TrialLoop:
    """The trial loop of ``params`` (the config's controller section) on ``experiment``:
    its law (:func:`law_of`), stopping rules and limits. ``limit_action`` (see
    :class:`~ilctrack.experiment.loop.TrialLoop`): ``pass`` for a simulation, ``hold`` or
    ``clip`` where the inputs go to a machine."""
    problem = experiment.problem
    return TrialLoop(
        law_of(experiment, params),
        problem.reference,
        stop_rules(experiment, params),
        max_trials=experiment.spec.max_trials(params),
        limits=problem.input_limits,
        limit_action=limit_action,
        keep_all=experiment.keep_all_trials,
    )


def result_of(
    cfg: ExperimentConfig,
    experiment: Experiment,
    loop: TrialLoop,
    *,
    plant_trials: int,
    wall_time_s: float,
    noisy: bool = False,
    artifacts: dict[str, np.ndarray] | None = None,
) -> RunResult:
    """The frozen result of a loop that has run (to its end or to where it stands)."""
    problem, history = experiment.problem, loop.history
    status = loop.status if loop.status is not None else RunStatus.MAX_ITERATIONS
    message = loop.message
    if status == RunStatus.MAX_ITERATIONS and noisy:
        message = (
            f"stopped at max_iterations without reaching tolerance {loop.rules.tolerance:g}: "
            "the measurement noise may keep the measured error above it"
        )
    m, p, N = problem.nominal.ninputs, problem.nominal.noutputs, problem.N
    return RunResult(
        config=cfg,
        status=status,
        reference=problem.reference,
        inputs=np.array(history.inputs).reshape(-1, N, m),
        outputs=np.array(history.outputs).reshape(-1, N, p),
        error_history=list(history.errors),
        plant_trials=plant_trials,
        wall_time_s=wall_time_s,
        message=message,
        solver_status=loop.solver_status,
        diagnostics={k: list(v) for k, v in history.diagnostics.items()},
        artifacts=artifacts or {},
        noise_free_error_history=list(history.noise_free) if noisy else None,
        trials_kept=history.kept(),
    )


def run_experiment(
    cfg: ExperimentConfig,
    on_trial: OnTrial | None = None,
    *,
    source: TrialSource | None = None,
) -> RunResult:
    """Run ``cfg`` to the end and return every trial. Never raises for a solver failure
    or a diverging iteration: those are statuses of the result. ``source`` defaults to
    the simulated actual plant of the config; any object with the
    :class:`~ilctrack.experiment.sources.TrialSource` protocol runs the trials instead."""
    from ilctrack.core.solve import SolverFailure

    start = time.perf_counter()
    experiment: Experiment = build_experiment(cfg)
    params = cfg.controller
    if source is None:
        source = SimulatedPlant(
            experiment.actual_plant("a simulated run"),
            experiment.plant_x0,
            experiment.disturbance,
            seed=cfg.seed,
        )
    try:
        loop = law_loop(experiment, params)
    except SolverFailure as failure:  # a law that failed to build: no trial was run
        loop = None
        failed = failure
    if loop is None:
        return RunResult(
            config=cfg,
            status=RunStatus.SOLVER_FAILED,
            reference=experiment.problem.reference,
            inputs=np.zeros((0, experiment.problem.N, experiment.problem.nominal.ninputs)),
            outputs=np.zeros((0, experiment.problem.N, experiment.problem.nominal.noutputs)),
            error_history=[],
            plant_trials=0,
            wall_time_s=time.perf_counter() - start,
            message=str(failed),
            solver_status=failed.status.value,
        )
    loop.on_trial = on_trial
    drive(loop, source)
    return result_of(
        cfg,
        experiment,
        loop,
        plant_trials=source.trials,
        wall_time_s=time.perf_counter() - start,
        noisy=_noisy(source),
        artifacts=experiment.spec.artifacts(loop.law),  # what the law made, after the last trial
    )


def _noisy(source: TrialSource) -> bool:
    disturbance = getattr(source, "disturbance", None)
    return disturbance is not None and disturbance.noisy
