"""The metrics of a run as a typed model, shared by writing (metrics.json), ``run --check``
and ``compare``.

metrics.json is a pure function of the config and the code, except for the keys in
:data:`VOLATILE_KEYS` (timings and timestamps) and :data:`PROVENANCE_KEYS` (which code ran
it). Two runs of one config give files that differ only on those lines.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import math

import numpy as np
from pydantic import BaseModel, ConfigDict

from ilctrack.core.signals import error_norm
from ilctrack.experiment.runner import RunResult, RunStatus
from ilctrack.results.provenance import provenance

# metrics.json keys that change from one run to the next: never compared.
VOLATILE_KEYS = ("wall_time_s", "created")
# metrics.json keys that say which code ran: a difference is reported, not a failure.
PROVENANCE_KEYS = ("git_commit", "git_dirty", "versions")


def finite_or_none(value: float) -> float | None:
    """JSON has no NaN or inf: a non-finite number is written as null."""
    return float(value) if math.isfinite(value) else None


def config_dump(cfg) -> dict:
    """The config as JSON data. A Ctrl-C is held back until it is made: raised inside
    pydantic's serializer (in a union's discriminator) it would become a warning and be
    lost, and the command would go on as if never interrupted."""
    from ilctrack.results.folders import sigint_held

    with sigint_held():
        return cfg.model_dump(mode="json")


def config_hash(cfg) -> str:
    text = json.dumps(config_dump(cfg), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


# The error floor is the mean and spread of the error over the last trials of a run.
FLOOR_TRIALS = 10


class ErrorFloor(BaseModel):
    """Mean and standard deviation (population) of the configured error norm over the
    last ``trials`` trials: where a noisy or filtered run settles."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mean: float | None
    std: float | None
    trials: int

    @classmethod
    def of(cls, history: list[float]) -> ErrorFloor:
        last = np.asarray(history[-FLOOR_TRIALS:], dtype=float)
        if last.size == 0 or not np.all(np.isfinite(last)):
            return cls(mean=None, std=None, trials=int(last.size))
        return cls(mean=float(last.mean()), std=float(last.std()), trials=int(last.size))


def limit_violation(inputs: np.ndarray, limits) -> float:
    """How far any input of any trial leaves ``limits`` [min, max]; 0 when inside or no
    limits."""
    if limits is None or inputs.size == 0:
        return 0.0
    with np.errstate(invalid="ignore"):
        worst = np.max(np.maximum(limits[0] - inputs, inputs - limits[1]))
    return float(max(worst, 0.0)) if math.isfinite(worst) else math.inf


class LocalContractionRecord(BaseModel):
    """The local eq. 47 of every update (ilctrack.criterion.contraction.local_contraction):
    a nonlinear (``kind: ode``) plant or model under a law that learns on G."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    norm_2: list[float | None]  # ||I - G_a,k G_n,k^-1||_2 of update k's linearisations
    basis: str


class Metrics(BaseModel):
    """One run's metrics; the field order is metrics.json's key order."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    controller: str
    status: RunStatus
    converged: bool
    # the last trial's error is below tolerance (whether or not the law learns: mpc and dc
    # end `completed` after every planned trial, never `converged`)
    on_target: bool
    iterations: int | None
    error_history: list[float | None]
    final_error: float | None
    final_error_norms: dict[str, float | None]
    tolerance: float
    norm: str
    trials: int
    plant_trials: int
    N: int
    dt: float
    max_abs_input: float | None
    input_limits: list[float] | None
    inputs_within_limits: bool | None
    limit_violation: float | None
    error_floor: ErrorFloor
    noise_free_error_history: list[float | None] | None
    noise_free_error_floor: ErrorFloor | None
    diagnostics: dict[str, list[float | None]]
    local_contraction: LocalContractionRecord | None = None
    message: str
    solver_status: str | None
    seed: int
    config_hash: str
    git_commit: str | None
    git_dirty: bool | None
    versions: dict[str, str]
    wall_time_s: float
    created: str

    @classmethod
    def of(cls, result: RunResult, created: dt.datetime | None = None) -> Metrics:
        cfg = result.config
        params = cfg.controller
        final = result.error_history[-1] if result.error_history else math.nan
        max_input = float(np.max(np.abs(result.inputs))) if result.inputs.size else math.nan
        limits = cfg.input_limits
        within = None
        if limits is not None and result.inputs.size:
            within = bool(np.all((result.inputs >= limits[0]) & (result.inputs <= limits[1])))
        final_errors = {}
        if result.outputs.size:
            last_error = result.reference - result.outputs[-1]
            final_errors = {
                n: finite_or_none(error_norm(last_error, n)) for n in ("inf", "2", "rms")
            }
        created = created or dt.datetime.now().astimezone()
        clean = result.noise_free_error_history
        return cls(
            name=cfg.name,
            controller=params.kind,
            status=result.status,
            converged=result.converged,
            on_target=bool(math.isfinite(final) and final < params.tolerance),
            iterations=result.iterations,
            error_history=[finite_or_none(e) for e in result.error_history],
            final_error=finite_or_none(final),
            final_error_norms=final_errors,
            tolerance=params.tolerance,
            norm=params.norm,
            trials=len(result.error_history),
            plant_trials=result.plant_trials,
            N=cfg.steps,
            dt=cfg.dt,
            max_abs_input=finite_or_none(max_input),
            input_limits=list(limits) if limits is not None else None,
            inputs_within_limits=within,
            limit_violation=finite_or_none(limit_violation(result.inputs, limits)),
            error_floor=ErrorFloor.of(result.error_history),
            noise_free_error_history=None if clean is None else [finite_or_none(e) for e in clean],
            noise_free_error_floor=None if clean is None else ErrorFloor.of(clean),
            diagnostics={
                name: [finite_or_none(v) for v in values]
                for name, values in sorted(result.diagnostics.items())
            },
            local_contraction=_local_contraction(result),
            message=result.message,
            solver_status=result.solver_status,
            seed=cfg.seed,
            config_hash=config_hash(cfg),
            **provenance(),
            wall_time_s=round(result.wall_time_s, 6),
            created=created.isoformat(timespec="seconds"),
        )

    def to_json(self) -> dict:
        """The mapping written to metrics.json (and compared by ``run --check``)."""
        return self.model_dump(mode="json")


def _local_contraction(result: RunResult) -> LocalContractionRecord | None:
    """The per-update local criterion of a run on a nonlinear model (None otherwise, or
    when the run kept only its first and last trials, so most u_k are gone)."""
    from ilctrack.criterion.contraction import local_contraction

    if result.trials_kept is not None:
        return None
    found = local_contraction(result.config, result.inputs)
    if found is None:
        return None
    return LocalContractionRecord(
        norm_2=[None if v is None else finite_or_none(v) for v in found.norm_2],
        basis=found.basis,
    )


def metrics(result: RunResult, created: dt.datetime | None = None) -> dict:
    """The metrics.json mapping of a run: :class:`Metrics` of ``result``, as JSON data."""
    return Metrics.of(result, created).to_json()
