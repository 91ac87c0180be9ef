"""Run an experiment: build the problem and the plant from a config, run the controller,
return a frozen :class:`RunResult` holding every trial."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ilctrack.config import (
    DCController,
    ExperimentConfig,
    ILCLQRController,
    ILCMFController,
    ILCQPController,
    MPCController,
)
from ilctrack.controllers.collocation import direct_collocation
from ilctrack.controllers.ilc import LearningLaw, LQRLaw, QPLaw
from ilctrack.controllers.model_free import ModelFreeLaw
from ilctrack.controllers.mpc import MPC
from ilctrack.models import DiscreteStateSpace, StateSpace
from ilctrack.plant import Plant
from ilctrack.problem import TrackingProblem
from ilctrack.reference import sample_reference
from ilctrack.signals import error_norm
from ilctrack.solve import SolverFailure

# What each controller needs to know of the plant, for Table 1.
MODEL_REQUIRED = {
    "mpc": "nominal model, every step",
    "dc": "nominal model, once",
    "ilc_qp": "nominal model (G_nominal)",
    "ilc_lqr": "nominal model (G_nominal)",
    "ilc_mf": "none (plant as a black box)",
}

OnTrial = Callable[[int, float], None]


def discretize(model_cfg, dt: float) -> DiscreteStateSpace:
    A, B, C = (np.asarray(M, dtype=float) for M in (model_cfg.A, model_cfg.B, model_cfg.C))
    return StateSpace(A=A, B=B, C=C).discretize(dt)


def build(cfg: ExperimentConfig) -> tuple[TrackingProblem, Plant]:
    """The problem a controller sees (nominal model) and the plant it is run on."""
    x0 = cfg.initial_state()
    problem = TrackingProblem(
        nominal=discretize(cfg.nominal, cfg.dt),
        reference=sample_reference(cfg.reference, cfg.steps, cfg.dt),
        x0=x0,
        input_limits=cfg.input_limits,
    )
    return problem, Plant(discretize(cfg.plant, cfg.dt), x0)


@dataclass(frozen=True)
class RunResult:
    """Every trial of one run. ``inputs`` ``(K, N, ninputs)``, ``outputs`` ``(K, N, noutputs)``,
    ``error_history[k]`` the configured norm of trial k's error (see ilctrack.signals)."""

    config: ExperimentConfig
    status: str  # converged | max_iterations | diverged | solver_failed
    reference: np.ndarray
    inputs: np.ndarray
    outputs: np.ndarray
    error_history: list[float]
    plant_trials: int
    wall_time_s: float
    message: str = ""
    solver_status: str | None = None  # how the failed solve ended, when status is solver_failed
    planned_outputs: np.ndarray | None = None  # collocation: the path on the nominal model
    step_sizes: list[float] = field(default_factory=list)  # model-free ILC: alpha_k
    constraint_residuals: list[float] = field(default_factory=list)  # ILC-QP: eq. 45 residual

    @property
    def converged(self) -> bool:
        return self.status == "converged"

    @property
    def iterations(self) -> int | None:
        """Learning updates until norm(e) < tolerance (trial index); None if never."""
        return len(self.error_history) - 1 if self.converged else None


class _Trials:
    """Collects trials and decides when to stop."""

    def __init__(self, cfg: ExperimentConfig, reference: np.ndarray, on_trial: OnTrial | None):
        self.params = cfg.controller
        self.reference = reference
        self.inputs: list[np.ndarray] = []
        self.outputs: list[np.ndarray] = []
        self.errors: list[float] = []
        self.on_trial = on_trial
        self.bound = math.inf

    def add(self, u: np.ndarray, y: np.ndarray) -> str | None:
        """Record a trial; return the final status if the run must stop here."""
        self.inputs.append(u)
        self.outputs.append(y)
        size = error_norm(self.reference - y, self.params.norm)
        self.errors.append(size)
        if self.on_trial is not None:
            self.on_trial(len(self.errors) - 1, size)
        if not math.isfinite(size) or size > self.bound:
            return "diverged"
        if size < self.params.tolerance:
            return "converged"
        factor = getattr(self.params, "divergence_factor", None)  # learning laws only
        if len(self.errors) == 1 and factor is not None:
            self.bound = factor * size
        return None


def run_experiment(cfg: ExperimentConfig, on_trial: OnTrial | None = None) -> RunResult:
    """Run ``cfg`` to the end and return every trial. Never raises for a solver failure
    or a diverging iteration: those are statuses of the result."""
    start = time.perf_counter()
    problem, plant = build(cfg)
    trials = _Trials(cfg, problem.reference, on_trial)
    params = cfg.controller
    status, message = "max_iterations", ""
    extras: dict = {}
    try:
        if isinstance(params, MPCController):
            status = _run_mpc(problem, plant, params, trials)
        elif isinstance(params, DCController):
            u, x = direct_collocation(problem, cfg.collocation)
            extras["planned_outputs"] = x[1:] @ problem.nominal.C.T
            status = trials.add(u, plant.run_trial(u)) or "max_iterations"
        else:
            status = _run_ilc(cfg, problem, plant, trials, extras)
    except SolverFailure as failure:
        # Nothing from the failed solve is used: the trials so far are kept, and stop here.
        status, message = "solver_failed", str(failure)
        extras["solver_status"] = failure.status.value
    if status == "diverged":
        message = f"error norm {trials.errors[-1]:.3g} exceeded the bound {trials.bound:.3g}"
    m, p = problem.nominal.ninputs, problem.nominal.noutputs
    N = problem.N
    return RunResult(
        config=cfg,
        status=status,
        reference=problem.reference,
        inputs=np.array(trials.inputs).reshape(-1, N, m),
        outputs=np.array(trials.outputs).reshape(-1, N, p),
        error_history=trials.errors,
        plant_trials=plant.trials,
        wall_time_s=time.perf_counter() - start,
        message=message,
        **extras,
    )


def _run_mpc(problem: TrackingProblem, plant: Plant, params: MPCController, trials: _Trials) -> str:
    mpc = MPC(problem, params)
    for _ in range(params.iterations):
        u, y = plant.run_closed_loop(mpc.policy, problem.N)
        status = trials.add(u, y)
        if status is not None:
            return status
    return "max_iterations"


def _learning_law(cfg: ExperimentConfig, problem: TrackingProblem, plant: Plant) -> LearningLaw:
    params = cfg.controller
    if isinstance(params, ILCQPController):
        return QPLaw(problem, params)
    if isinstance(params, ILCLQRController):
        return LQRLaw(problem, params)
    assert isinstance(params, ILCMFController)
    # The model-free law gets the plant only as a black box that runs a trial.
    return ModelFreeLaw(params, plant.run_trial, x0_is_zero=not np.any(problem.x0))


def _run_ilc(
    cfg: ExperimentConfig, problem: TrackingProblem, plant: Plant, trials: _Trials, extras: dict
) -> str:
    params = cfg.controller
    if params.init == "dc":
        u, _ = direct_collocation(problem, cfg.collocation)
    else:
        u = np.zeros((problem.N, problem.nominal.ninputs))
    law = _learning_law(cfg, problem, plant)
    for k in range(params.max_iterations + 1):
        status = trials.add(u, plant.run_trial(u))
        if status is not None:
            break
        if k == params.max_iterations:
            status = "max_iterations"
            break
        u = law.update(u, problem.reference - trials.outputs[-1])
    if isinstance(law, ModelFreeLaw):
        extras["step_sizes"] = law.steps
    if isinstance(law, QPLaw):
        extras["constraint_residuals"] = law.residuals
    return status
