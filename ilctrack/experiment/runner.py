"""Run an experiment: one generic trial loop for every controller, into a frozen
:class:`RunResult` holding every trial.

The loop (:func:`run_loop`) is the only code that talks to a trial source: it runs the
controller's plan, records the trial, runs the experiments the controller requests and
hands their measurements back to its pure update.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING

import numpy as np

from ilctrack.experiment.build import Experiment, build_experiment
from ilctrack.core.protocol import Controller, Policy, Trial
from ilctrack.core.filters import robust
from ilctrack.experiment.plant import SimulatedPlant
from ilctrack.core.signals import NormKind, error_norm
from ilctrack.core.solve import SolverFailure
from ilctrack.experiment.sources import TrialSource

if TYPE_CHECKING:
    from ilctrack.config.experiment import ExperimentConfig


class RunStatus(StrEnum):
    CONVERGED = "converged"  # norm(e) < tolerance
    MAX_ITERATIONS = "max_iterations"  # a learning law ran every update without converging
    COMPLETED = "completed"  # a controller that does not learn (dc, mpc) ran its trials
    DIVERGED = "diverged"  # non-finite error, or past divergence_factor x the first error
    SOLVER_FAILED = "solver_failed"  # a solve did not end optimal; see solver_status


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
    # plant trials run up to and including trial k (requested experiments count): k + 1
    # for a law that asks for none, 2 k + 1 for model-free ILC's one experiment an update
    plant_trials_at: list[int] = field(default_factory=list)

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


class _Trials:
    """Collects trials and decides when to stop."""

    def __init__(
        self,
        reference: np.ndarray,
        norm: NormKind,
        tolerance: float,
        divergence_factor: float | None,
        on_trial: OnTrial | None,
        growth_window: int = 0,
        keep_all: bool = True,
        learning: bool = True,
    ):
        self.reference = reference
        # a controller that does not learn (mpc, dc) runs every planned trial: an error
        # below tolerance is reported (metrics' on_target), it does not stop the run
        self.learning = learning
        self.norm, self.tolerance, self.divergence_factor = norm, tolerance, divergence_factor
        self.growth_window = growth_window
        self.rising = 0  # consecutive trials whose error rose
        self.inputs: list[np.ndarray] = []
        self.outputs: list[np.ndarray] = []
        self.errors: list[float] = []
        self.on_trial = on_trial
        self.bound = math.inf
        self.noise_free: list[float] = []
        self.plant_trials_at: list[int] = []  # source.trials after each trial (run_loop)
        self.keep_all = keep_all

    def add(
        self, u: np.ndarray, y: np.ndarray, clean: np.ndarray | None = None
    ) -> RunStatus | None:
        """Record a trial (``clean``: its output without measurement noise, when the source
        knows it); return the final status if the run must stop here."""
        if clean is not None:
            self.noise_free.append(error_norm(self.reference - clean, self.norm))
        if not self.keep_all and len(self.inputs) == 2:  # keep the first and the latest
            self.inputs.pop()
            self.outputs.pop()
        self.inputs.append(u)
        self.outputs.append(y)
        size = error_norm(self.reference - y, self.norm)
        self.errors.append(size)
        if self.on_trial is not None:
            self.on_trial(len(self.errors) - 1, size)
        if not math.isfinite(size) or size > self.bound:
            return RunStatus.DIVERGED
        if size < self.tolerance and self.learning:
            return RunStatus.CONVERGED
        self.rising = self.rising + 1 if len(self.errors) > 1 and size > self.errors[-2] else 0
        if self.growth_window and self.rising >= self.growth_window and size > self.errors[0]:
            return RunStatus.DIVERGED
        if len(self.errors) == 1 and self.divergence_factor is not None:
            self.bound = self.divergence_factor * size
        return None


def _run(source: TrialSource, plan, N: int) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(plan, Policy):
        return source.run_closed_loop(plan, N)
    return plan, source.run(plan)


def run_loop(
    controller: Controller,
    source: TrialSource,
    trials: _Trials,
    diagnostics: dict[str, list[float]],
) -> RunStatus:
    """Trial 0 from ``controller.start()``, then update after update until a trial
    converges, diverges, or ``controller.max_trials`` have run."""
    N = trials.reference.shape[0]
    plan, state = controller.start()
    for k in range(controller.max_trials):
        u, y = _run(source, plan, N)
        trials.plant_trials_at.append(source.trials)
        status = trials.add(u, y, getattr(source, "last_noise_free", None))
        if status is not None:
            return status
        if k == controller.max_trials - 1:
            break
        trial = Trial(u=u, y=y, e=trials.reference - y)
        measured = tuple(_run(source, r.u, N)[1] for r in controller.requests(state, trial))
        # a law whose experiments depend on the first ones' results (an optional hook)
        follow_up = getattr(controller, "follow_up", None)
        if follow_up is not None:
            measured += tuple(_run(source, r.u, N)[1] for r in follow_up(state, trial, measured))
        update = controller.update(state, trial, measured)
        plan, state = update.plan, update.state
        for name, value in update.diagnostics.items():
            diagnostics.setdefault(name, []).append(float(value))
    return RunStatus.MAX_ITERATIONS


def run_experiment(
    cfg: ExperimentConfig,
    on_trial: OnTrial | None = None,
    *,
    source: TrialSource | None = None,
) -> RunResult:
    """Run ``cfg`` to the end and return every trial. Never raises for a solver failure
    or a diverging iteration: those are statuses of the result. ``source`` defaults to
    the simulated actual plant of the config."""
    start = time.perf_counter()
    experiment: Experiment = build_experiment(cfg)
    problem, params = experiment.problem, cfg.controller
    if source is None:
        source = SimulatedPlant(
            experiment.actual_plant("a simulated run"),
            experiment.plant_x0,
            experiment.disturbance,
            seed=cfg.seed,
        )
    trials = _Trials(
        problem.reference,
        params.norm,
        params.tolerance,
        getattr(params, "divergence_factor", None),
        on_trial,
        growth_window=getattr(params, "growth_window", 0),
        keep_all=experiment.keep_all_trials,
        learning=experiment.spec.learning,
    )
    diagnostics: dict[str, list[float]] = {}
    artifacts: dict[str, np.ndarray] = {}
    message, solver_status = "", None
    built = None
    try:
        built = controller = experiment.spec.build(params, problem)
        if experiment.spec.learning:  # Q-filter and learning gain (ilctrack.core.filters)
            limits = problem.input_limits if getattr(controller, "enforces_limits", False) else None
            controller = robust(controller, params, problem.dt, limits)
        status = run_loop(controller, source, trials, diagnostics)
        if status == RunStatus.MAX_ITERATIONS and not experiment.spec.learning:
            status = RunStatus.COMPLETED  # nothing iterated: every planned trial ran
    except SolverFailure as failure:
        # Nothing from the failed solve is used: the trials so far are kept, and stop here.
        status, message = RunStatus.SOLVER_FAILED, str(failure)
        solver_status = failure.status.value
    if built is not None:  # what the controller made, as it stands after the last trial
        artifacts = experiment.spec.artifacts(built)
    if status == RunStatus.DIVERGED:
        last = trials.errors[-1]
        if math.isfinite(last) and last <= trials.bound:
            message = (
                f"sustained growth: the error rose at each of the last {trials.rising} trials, "
                f"to {last / trials.errors[0]:.3g} times the first trial's "
                f"(controller.growth_window = {trials.growth_window})"
            )
        elif math.isfinite(last):
            message = (
                f"error norm {last:.3g} exceeded the bound {trials.bound:.3g} "
                f"(divergence_factor x the first trial's error)"
            )
        else:
            message = f"trial {len(trials.errors) - 1}'s error is not a finite number: it blew up"
    if status == RunStatus.MAX_ITERATIONS and _noisy(source):
        message = (
            f"stopped at max_iterations without reaching tolerance {params.tolerance:g}: "
            "the measurement noise may keep the measured error above it"
        )
    m, p, N = problem.nominal.ninputs, problem.nominal.noutputs, problem.N
    K = len(trials.errors)
    kept = None if trials.keep_all else (tuple(range(K)) if K <= 2 else (0, K - 1))
    return RunResult(
        config=cfg,
        status=status,
        reference=problem.reference,
        inputs=np.array(trials.inputs).reshape(-1, N, m),
        outputs=np.array(trials.outputs).reshape(-1, N, p),
        error_history=trials.errors,
        plant_trials=source.trials,
        wall_time_s=time.perf_counter() - start,
        message=message,
        solver_status=solver_status,
        diagnostics=diagnostics,
        artifacts=artifacts,
        noise_free_error_history=trials.noise_free if _noisy(source) else None,
        trials_kept=kept,
        plant_trials_at=trials.plant_trials_at,
    )


def _noisy(source: TrialSource) -> bool:
    disturbance = getattr(source, "disturbance", None)
    return disturbance is not None and disturbance.noisy
