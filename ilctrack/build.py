"""From a validated config to what a run needs: the problem a controller sees, the plant
it runs on, and the law's specification. Math below, configuration above: everything
under this module takes arrays and operators, never a config.

:func:`build_experiment` discretises both models once, builds the
:class:`~ilctrack.problem.TrackingProblem`, and runs the law's own check on it (and the
generic cost check), raising ``ValueError("dotted.field: ...")``. Validation calls it,
and the run reuses what it built.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ilctrack.config import ExperimentConfig, SampledReference
from ilctrack.controllers import REGISTRY
from ilctrack.controllers.base import LawSpec
from ilctrack.controllers.collocation import CollocationPlan, waypoint_steps
from ilctrack.models import DiscreteStateSpace
from ilctrack.numerics import discretize
from ilctrack.operators import MAX_LIFTED, DenseLifted
from ilctrack.problem import TrackingProblem
from ilctrack.reference import paper_circle

# What the trial history of one run may take in memory (inputs and outputs of every trial,
# kept twice while the result is assembled). Past FULL_HISTORY_BYTES only the first and the
# last trial's arrays are kept (every trial's error norm still is): at N = 100,000 with 2
# inputs and 2 outputs, 51 trials would keep 326 MB, the two ends 13 MB. Runs whose two
# ends alone pass MAX_HISTORY_BYTES are refused before they start.
FULL_HISTORY_BYTES = 64 * 1024**2
MAX_HISTORY_BYTES = 2 * 1024**3


@dataclass(frozen=True)
class Experiment:
    config: ExperimentConfig
    problem: TrackingProblem  # what the controller sees: the nominal model
    plant_model: DiscreteStateSpace  # the actual plant, for the trial source only
    spec: LawSpec

    @property
    def max_trials(self) -> int:
        return self.spec.max_trials(self.config.controller)

    def history_bytes(self, trials: int | None = None) -> int:
        """Memory of ``trials`` kept trials (default all: u and y of every main trial,
        twice)."""
        model = self.problem.nominal
        per_trial = self.problem.N * (model.ninputs + model.noutputs) * 8
        return 2 * per_trial * (self.max_trials if trials is None else trials)

    @property
    def keep_all_trials(self) -> bool:
        """Whether every trial's u and y are kept, or only the first and the last."""
        return self.history_bytes() <= FULL_HISTORY_BYTES


def sample_reference(cfg: ExperimentConfig) -> np.ndarray:
    """The reference ``(N, noutputs)`` at t = dt ... N dt (see ilctrack.signals)."""
    ref = cfg.reference
    if isinstance(ref, SampledReference):
        return np.asarray(ref.values, dtype=float)
    return paper_circle(cfg.steps, cfg.dt, radius=ref.radius, center=ref.center, laps=ref.laps)


def collocation_plan(cfg: ExperimentConfig, nstates: int) -> CollocationPlan | None:
    col = cfg.collocation
    if col is None:
        return None
    terminal = np.zeros(nstates) if col.terminal_state is None else np.asarray(col.terminal_state)
    return CollocationPlan(
        steps=tuple(waypoint_steps([wp.fraction for wp in col.waypoints], cfg.steps)),
        positions=tuple(tuple(wp.position) for wp in col.waypoints),
        terminal_state=terminal.astype(float),
        solver=col.solver,
    )


def build_experiment(cfg: ExperimentConfig) -> Experiment:
    """The built experiment of ``cfg`` (made once per config object and kept on it)."""
    built = cfg._built
    if isinstance(built, Experiment) and built.config is cfg:
        return built
    # Every controller and the plant run on the ZOH discretisation (paper eq. 11-12).
    plant = discretize(cfg.plant.A, cfg.plant.B, cfg.plant.C, cfg.dt, "plant")
    nominal = discretize(cfg.nominal.A, cfg.nominal.B, cfg.nominal.C, cfg.dt, "nominal")
    problem = TrackingProblem(
        nominal=nominal,
        reference=sample_reference(cfg),
        x0=cfg.initial_state(),
        input_limits=cfg.input_limits,
        collocation=collocation_plan(cfg, nominal.nstates),
        representation=cfg.nominal.representation,
    )
    m, p, N = nominal.ninputs, nominal.noutputs, problem.N
    if cfg.nominal.representation == "lifted" and not DenseLifted.fits(N, m, p):
        raise ValueError(
            f"nominal.representation: a dense lifted G is (N noutputs) x (N ninputs) = "
            f"{N * p}x{N * m} for N = {N}; at most {MAX_LIFTED} rows and columns: use "
            "representation operator (or auto)"
        )
    spec = REGISTRY[cfg.controller.kind]
    spec.check(cfg.controller, problem)
    experiment = Experiment(config=cfg, problem=problem, plant_model=plant, spec=spec)
    cost = experiment.history_bytes(None if experiment.keep_all_trials else 2)
    if cost > MAX_HISTORY_BYTES:
        raise ValueError(
            f"duration: {experiment.max_trials} trials of N = {problem.N} samples would keep "
            f"{cost / 1024**3:.1f} GB of trial history; at most "
            f"{MAX_HISTORY_BYTES / 1024**3:.0f} GB: shorten duration, lengthen dt or run "
            "fewer iterations"
        )
    cfg._built = experiment
    return experiment
