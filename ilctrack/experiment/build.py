"""From a validated config to what a run needs: the problem a controller sees, the plant
it runs on, and the law's specification. Math below, configuration above: everything
under this module takes arrays and operators, never a config.

:func:`build_experiment` discretises both models once, builds the
:class:`~ilctrack.core.problem.TrackingProblem`, and runs the law's own check on it (and the
generic cost check), raising ``ValueError("dotted.field: ...")``. Validation calls it,
and the run reuses what it built.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ilctrack.config.experiment import (
    CsvReference,
    ExperimentConfig,
    FigureEight,
    OdeEquations,
    SampledReference,
    WaypointPath,
)
from ilctrack.controllers import REGISTRY
from ilctrack.controllers.base import LawSpec
from ilctrack.core.collocation import CollocationPlan, waypoint_steps
from ilctrack.core.filters import QFilter, check_filter
from ilctrack.core.models import DiscreteStateSpace
from ilctrack.core.numerics import discretize
from ilctrack.core.operators import MAX_LIFTED, DenseLifted
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.reference import figure_eight, paper_circle, read_csv_reference, waypoint_path
from ilctrack.core.solve import SolverFailure
from ilctrack.experiment.plant import PlantDisturbance

if TYPE_CHECKING:  # casadi is imported only where a kind: ode model is built
    from ilctrack.core.nonlinear import DiscreteOde

# What the trial history of one run may take in memory (inputs and outputs of every trial,
# kept twice while the result is assembled). Past FULL_HISTORY_BYTES only the first and the
# last trial's arrays are kept (every trial's error norm still is): at N = 100,000 with 2
# inputs and 2 outputs, 51 trials would keep 326 MB, the two ends 13 MB. Runs whose two
# ends alone pass MAX_HISTORY_BYTES are refused before they start.
FULL_HISTORY_BYTES = 64 * 1024**2
MAX_HISTORY_BYTES = 2 * 1024**3
# Direct collocation is one cvxpy problem with N (nstates + ninputs) variables: measured
# here, 100,000 variables took 290 MB peak and 25 s (about 1.5 kB a variable), so this
# bound is about 750 MB and a few minutes.
MAX_COLLOCATION_VARIABLES = 500_000
# Q of a constant must be that constant (DC gain 1) to this accuracy, or the filter is
# refused: a design whose rounding alone moves a constant input by 1e-6 is not the
# filter the config asks for.
FILTER_DC_TOLERANCE = 1e-6


@dataclass(frozen=True)
class Experiment:
    config: ExperimentConfig
    problem: TrackingProblem  # what the controller sees: the nominal model
    # the actual plant, for the trial source only (DiscreteOde: a nonlinear kind: ode)
    plant_model: DiscreteStateSpace | DiscreteOde | None
    spec: LawSpec
    disturbance: PlantDisturbance | None = None  # for the trial source only

    @property
    def max_trials(self) -> int:
        return self.spec.max_trials(self.config.controller)

    @property
    def plant_x0(self) -> np.ndarray:
        """The plant's initial state (zeros of its own size when x0 is left out)."""
        return self.config.plant_initial_state()

    def actual_plant(self, what: str) -> DiscreteStateSpace | DiscreteOde:
        """The plant's model, or ValueError("plant: ...") for a learning-only config."""
        if self.plant_model is None:
            raise ValueError(
                f"plant: {what} needs the actual plant, and this config has none (a config "
                "without `plant` is for `ilctrack learn` on a real machine)"
            )
        return self.plant_model

    def history_bytes(self, trials: int | None = None) -> int:
        """Memory of ``trials`` kept trials (default all: u and y of every main trial,
        twice)."""
        model = self.problem.nominal
        trials = self.max_trials if trials is None else trials
        return history_bytes(self.problem.N, model.ninputs, model.noutputs, trials)

    @property
    def keep_all_trials(self) -> bool:
        """Whether every trial's u and y are kept, or only the first and the last."""
        return self.history_bytes() <= FULL_HISTORY_BYTES

    def kept_history_bytes(self) -> int:
        """Memory of the trials a run keeps (all of them, or the first and the last)."""
        return self.history_bytes(None if self.keep_all_trials else 2)


def history_bytes(N: int, ninputs: int, noutputs: int, trials: int) -> int:
    """Memory of ``trials`` kept trials of N samples: u and y of each, held twice while
    the result is assembled."""
    return 2 * N * (ninputs + noutputs) * 8 * trials


def kept_history_bytes(N: int, ninputs: int, noutputs: int, max_trials: int) -> int:
    """What a run of at most ``max_trials`` trials keeps: every trial while that fits
    FULL_HISTORY_BYTES, else the first and the last."""
    every = history_bytes(N, ninputs, noutputs, max_trials)
    return every if every <= FULL_HISTORY_BYTES else history_bytes(N, ninputs, noutputs, 2)


def sample_reference(cfg: ExperimentConfig) -> np.ndarray:
    """The reference ``(N, noutputs)`` at t = dt ... N dt (see ilctrack.core.signals)."""
    ref, N, dt = cfg.reference, cfg.steps, cfg.dt
    if isinstance(ref, SampledReference):
        return np.asarray(ref.values, dtype=float)
    if isinstance(ref, CsvReference):
        return read_csv_reference(ref.path, N, dt, cfg.nominal.noutputs, ref.resample)
    if isinstance(ref, FigureEight):
        return figure_eight(N, dt, amplitude=ref.amplitude, center=ref.center, laps=ref.laps)
    if isinstance(ref, WaypointPath):
        times = None if ref.times is None else np.asarray(ref.times)
        return waypoint_path(N, dt, np.asarray(ref.points), times)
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


def ode_discrete_model(
    model: OdeEquations, dt: float, x0: np.ndarray, field: str
) -> DiscreteStateSpace | DiscreteOde:
    """A ``kind: ode`` model at dt: the exact ZOH of its Jacobians when it is linear (the
    same experiment as the matrix form), the RK4 ZOH discretisation otherwise
    (:mod:`ilctrack.core.nonlinear`). ValueError("<field>.dynamics.<state>: ...") when f
    or its Jacobian is not finite at x0 (with u = 0), or h for ``outputs``."""
    ode = model.ode_model()
    if x0.shape != (ode.nstates,):
        x0 = np.zeros(ode.nstates)  # the plant's own rest state (x0 left out)
    u0 = np.zeros(ode.ninputs)
    with np.errstate(all="ignore"):
        xdot, y = ode.evaluate(x0, u0)
        A, B, C = ode.jacobians(x0, u0)
    for i, state in enumerate(ode.states):
        for what, values in (("value", xdot[i : i + 1]), ("derivative", np.r_[A[i], B[i]])):
            if not np.all(np.isfinite(values)):
                raise ValueError(
                    f"{field}.dynamics.{state}: its {what} at x0 = {x0.tolist()} (u = 0) is "
                    "not finite; check the expression (a division by zero, log or sqrt of "
                    "a non-positive number?)"
                )
    for i, name in enumerate(ode.outputs):
        if not (np.isfinite(y[i]) and np.all(np.isfinite(C[i]))):
            raise ValueError(
                f"{field}.outputs.{name}: its value or derivative at x0 = {x0.tolist()} is "
                "not finite; check the expression"
            )
    if ode.is_linear:
        linear = ode.state_space()
        return discretize(linear.A, linear.B, linear.C, dt, field)
    discrete = ode.discretize(dt, substeps=model.substeps, x0=x0, compiled=model.compile)
    try:
        discrete.compile_now()
    except (RuntimeError, OSError) as exc:  # gcc failed, an unwritable cache folder
        raise ValueError(f"{field}.compile: {exc}") from None
    return discrete


def discrete_model(model, dt: float, field: str, x0: np.ndarray | None = None):
    """A config's model at the sample time dt: ZOH of a continuous one (paper eq. 11-12),
    or a discrete one as given (its own dt must be the config's); a ``kind: ode`` model by
    :func:`ode_discrete_model` (from ``x0``)."""
    if isinstance(model, OdeEquations):
        return ode_discrete_model(
            model, dt, np.zeros(model.nstates) if x0 is None else np.asarray(x0, float), field
        )
    A, B, C = model.state_space()
    if model.dt is None:
        return discretize(A, B, C, dt, field)
    if abs(model.dt - dt) > 1e-12 * dt:
        raise ValueError(
            f"{field}.dt: a discrete-time model sampled at {model.dt:g} s, but the config's "
            f"dt is {dt:g} s; resample the model or use its dt"
        )
    A, B, C = (np.asarray(M, dtype=float) for M in (A, B, C))
    return DiscreteStateSpace(A=A, B=B, C=C, dt=dt)


def _uses_collocation(cfg: ExperimentConfig) -> bool:
    return cfg.controller.collocation_use() is not None


def _levels(levels, width: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(levels, dtype=float), (width,)).copy()


def _repeating(rep, cfg: ExperimentConfig, width: int) -> np.ndarray:
    """The repeating disturbance ``(N, width)`` at the sample times of its signal."""
    N = cfg.steps
    if rep.kind == "constant":
        return np.tile(_levels(rep.value, width), (N, 1))
    if rep.kind == "sinusoid":
        # inputs are held from t = k dt, outputs are sampled at t = (k + 1) dt (signals.py)
        t = cfg.dt * (np.arange(N) + (1 if rep.at == "output" else 0))
        wave = np.sin(2 * np.pi * rep.frequency_hz * t + rep.phase)
        return wave[:, None] * _levels(rep.amplitude, width)
    from ilctrack.core import csvio

    try:
        text = csvio.read_text(rep.file)
    except csvio.CsvError as exc:
        raise ValueError(f"disturbance.repeating.file: cannot read {exc}") from None
    try:  # N rows x width values, no header (``#`` comments, ``,`` ``;`` or tab)
        table = csvio.parse_table(text, source=rep.file, header=False)
        if table.width != width or len(table.rows) != N:
            raise ValueError(
                f"disturbance.repeating.file: must hold N x {rep.at}s = {N}x{width} finite "
                f"numbers, got {len(table.rows)}x{table.width}: {rep.file}"
            )
        values = table.numbers(list(range(width)))
    except csvio.CsvError as exc:
        raise ValueError(f"disturbance.repeating.file: {exc}") from None
    return values


def plant_disturbance(cfg: ExperimentConfig, nstates: int) -> PlantDisturbance | None:
    """The config's ``disturbance:`` as the arrays the simulated plant applies."""
    d = cfg.disturbance
    if d is None:
        return None
    m, p, N = cfg.nominal.ninputs, cfg.nominal.noutputs, cfg.steps
    repeated = {"input": np.zeros((N, m)), "output": np.zeros((N, p))}
    if d.repeating is not None:
        width = m if d.repeating.at == "input" else p
        repeated[d.repeating.at] = _repeating(d.repeating, cfg, width)
    varying = {"input": np.zeros(m), "output": np.zeros(p)}
    if d.trial_varying is not None:
        at = d.trial_varying.at
        varying[at] = _levels(d.trial_varying.sigma, m if at == "input" else p)
    noise = d.measurement_noise
    x0 = d.initial_state
    return PlantDisturbance(
        input=repeated["input"],
        output=repeated["output"],
        input_sigma=varying["input"],
        output_sigma=varying["output"],
        noise_sigma=np.zeros(p) if noise is None else _levels(noise.sigma, p),
        x0_sigma=np.zeros(nstates) if x0 is None else _levels(x0.sigma, nstates),
    )


def _check_filter_works(q_filter, dt: float, N: int) -> None:
    """ValueError("controller.q_filter...") unless Q, as designed, passes a constant of N
    samples as it should: its DC gain is 1 (|H(0)|^2 = 1, ilctrack.core.filters), so Q of
    ones is ones. A cutoff far below 1 / (N dt) puts the poles at z = 1 within rounding,
    and the design or the filtering fails (LinAlgError) or gives a wrong number."""
    Q = QFilter(q_filter.cutoff_hz, q_filter.order, dt, q_filter.padding)
    try:
        with np.errstate(all="ignore"):
            passed = Q.apply(np.ones((N, 1)))
        worst = float(np.max(np.abs(passed - 1.0)))
    except (np.linalg.LinAlgError, ValueError, ZeroDivisionError, FloatingPointError) as exc:
        worst, why = math.inf, str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    else:
        why = f"it turns a constant 1 into values off by up to {worst:.3g}"
    if not worst <= FILTER_DC_TOLERANCE:  # NaN fails too
        raise ValueError(
            f"controller.q_filter.cutoff_hz: an order-{q_filter.order} filter at "
            f"{q_filter.cutoff_hz:g} Hz cannot be applied at dt = {dt:g} s ({why}): "
            f"raise the cutoff (a trial of N = {N} lasts {N * dt:g} s, so 1 / (N dt) = "
            f"{1 / (N * dt):.3g} Hz) or lower the order"
        )


def check_nonlinear_nominal(cfg: ExperimentConfig, spec: LawSpec) -> None:
    """ValueError("nominal: ...") unless the law can run on a nonlinear nominal model: the
    model-based laws that learn on its linearisation along the trajectory it predicts for
    the current input (TrackingProblem.G_at) and the model-free ones, which use only its
    dimensions, declare so (their config's ``nonlinear_nominal``). ``dc`` and ``init: dc``
    solve the collocation NLP on the model (ilctrack.core.collocation_nlp)."""
    from ilctrack.controllers import REGISTRY

    label = spec.label_for(cfg.controller)
    if not cfg.controller.nonlinear_nominal:
        able = [k for k, s in REGISTRY.items() if s.config.nonlinear_nominal]
        raise ValueError(
            f"nominal: {label} needs a linear nominal model, and this one (kind: ode) is "
            f"nonlinear; on a nonlinear model ilctrack runs {', '.join(able)}"
        )


def build_experiment(cfg: ExperimentConfig) -> Experiment:
    """The built experiment of ``cfg`` (made once per config object and kept on it)."""
    built = cfg._built
    if isinstance(built, Experiment) and built.config is cfg:
        return built
    spec = REGISTRY[cfg.controller.kind]
    # Count first, allocate after: what the run would keep, and what collocation would
    # solve, follow from the config's sizes alone, so a config past them is refused before
    # the reference, the models or the law's precomputation take any memory.
    nstates, ninputs, noutputs = cfg.model_dims()
    N = cfg.steps
    max_trials = spec.max_trials(cfg.controller)
    cost = kept_history_bytes(N, ninputs, noutputs, max_trials)
    if cost > MAX_HISTORY_BYTES:
        raise ValueError(
            f"duration: {max_trials} trials of N = {N} samples would keep "
            f"{cost / 1024**3:.1f} GB of trial history; at most "
            f"{MAX_HISTORY_BYTES / 1024**3:.0f} GB: shorten duration, lengthen dt or run "
            "fewer iterations"
        )
    if cfg.collocation is not None and _uses_collocation(cfg):
        variables = N * (nstates + ninputs)
        if variables > MAX_COLLOCATION_VARIABLES:
            raise ValueError(
                f"duration: direct collocation over N = {N} samples has {variables} "
                f"variables; at most {MAX_COLLOCATION_VARIABLES} (about 750 MB): use "
                "init: zeros, a shorter trial or a longer dt"
            )
    # Every controller and the plant run on the ZOH discretisation (paper eq. 11-12).
    plant = (
        None
        if cfg.plant is None
        else discrete_model(cfg.plant, cfg.dt, "plant", cfg.plant_initial_state())
    )
    nominal = discrete_model(cfg.nominal, cfg.dt, "nominal", cfg.initial_state())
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
    if not isinstance(nominal, DiscreteStateSpace):
        check_nonlinear_nominal(cfg, spec)
    try:
        spec.check(cfg.controller, problem)
    except SolverFailure as exc:
        # the law's check built what the run needs (mpc_ilc: its inner MPC's QP) and a
        # solve failed: a config this law cannot run, said in one line
        raise ValueError(
            f"controller: {spec.label_for(cfg.controller)} cannot be built for this config: {exc}"
        ) from None
    measures_state = cfg.controller.measures_state()
    if plant is not None and measures_state and plant.nstates != nominal.nstates:
        raise ValueError(
            f"plant: {spec.label_for(cfg.controller)} measures the plant's full state, and "
            f"the plant has {plant.nstates} states where the nominal model has "
            f"{nominal.nstates}; give the MPC an observer (output feedback) to run on it"
        )
    if getattr(cfg.controller, "q_filter", None) is not None:
        check_filter(cfg.controller.q_filter, cfg.dt, problem.N)
        _check_filter_works(cfg.controller.q_filter, cfg.dt, problem.N)
    experiment = Experiment(
        config=cfg,
        problem=problem,
        plant_model=plant,
        spec=spec,
        disturbance=None if plant is None else plant_disturbance(cfg, plant.nstates),
    )
    assert experiment.kept_history_bytes() == cost  # the count above was this
    cfg._built = experiment
    return experiment
