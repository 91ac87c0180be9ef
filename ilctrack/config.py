"""Experiment configs: the schema. YAML in, typed objects out.

Structure is checked here (shapes, dimensions that must agree, names); numerical checks
on the built problem (discretisation, invertibility, weights, what a law can afford) run
in :func:`ilctrack.build.build_experiment`, which validation calls too. Errors name the
dotted field (``plant.B``) and the shapes involved. Each controller's section is the
``Config`` model of its own module under :mod:`ilctrack.controllers`.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, Union

import numpy as np
from pydantic import Field, PrivateAttr, ValidationInfo, field_validator, model_validator

from ilctrack.controllers import REGISTRY
from ilctrack.controllers.collocation import waypoint_steps
from ilctrack.schema import Integer, Matrix, Number, Schema, shape

_Schema = Schema
_shape = shape

# Limits that keep a valid config runnable: past these, arrays would not fit in memory.
MAX_STEPS = 1_000_000  # samples in one trial
MAX_STATES = 500  # states of a model (A is nstates x nstates)
MAX_SIGNALS = 100  # inputs or outputs of a model


class LTIModel(_Schema):
    """A continuous-time LTI system dx/dt = A x + B u, y = C x (paper eq. 5-6)."""

    A: Matrix = Field(description="State matrix, nstates x nstates.")
    B: Matrix = Field(description="Input matrix, nstates x ninputs.")
    C: Matrix = Field(description="Output matrix, noutputs x nstates.")

    @field_validator("A")
    @classmethod
    def _square(cls, A: Matrix) -> Matrix:
        rows, cols = _shape(A)
        if rows != cols:
            raise ValueError(f"must be square (nstates x nstates), got {rows}x{cols}")
        if rows > MAX_STATES:
            raise ValueError(f"has {rows} states; ilctrack takes at most {MAX_STATES}")
        return A

    @field_validator("B")
    @classmethod
    def _fits_A(cls, B: Matrix, info: ValidationInfo) -> Matrix:
        rows, cols = _shape(B)
        if cols > MAX_SIGNALS:
            raise ValueError(f"has {cols} inputs (columns); ilctrack takes at most {MAX_SIGNALS}")
        if "A" in info.data and rows != len(info.data["A"]):
            n = len(info.data["A"])
            raise ValueError(f"must have nstates = {n} rows to fit A ({n}x{n}), got {rows}x{cols}")
        return B

    @field_validator("C")
    @classmethod
    def _fits_A_columns(cls, C: Matrix, info: ValidationInfo) -> Matrix:
        rows, cols = _shape(C)
        if rows > MAX_SIGNALS:
            raise ValueError(f"has {rows} outputs (rows); ilctrack takes at most {MAX_SIGNALS}")
        if "A" in info.data and cols != len(info.data["A"]):
            n = len(info.data["A"])
            raise ValueError(
                f"must have nstates = {n} columns to fit A ({n}x{n}), got {rows}x{cols}"
            )
        return C

    @property
    def nstates(self) -> int:
        return len(self.A)

    @property
    def ninputs(self) -> int:
        return len(self.B[0])

    @property
    def noutputs(self) -> int:
        return len(self.C)

    def dims(self) -> tuple[int, int, int]:
        return self.nstates, self.ninputs, self.noutputs


class NominalModel(LTIModel):
    """The model the controller believes, and how its lifted G (eq. 17) is held."""

    representation: Literal["auto", "lifted", "operator"] = Field(
        "auto",
        description="How G_nominal is held: lifted (the dense matrix, up to 4000 rows or "
        "columns), operator (simulations, any N), auto (dense while it fits).",
    )


class PaperCircle(_Schema):
    """Paper eq. 1-3: a circle run once with theta(t) = 2 pi (3 s^2 - 2 s^3), s = t / T.

    For T = 10 s this is exactly eq. 1 integrated: theta = 3 pi t^2 / 50 - pi t^3 / 250,
    which starts and ends at rest. Sampled at t = dt, 2 dt, ..., N dt.
    """

    kind: Literal["paper_circle"] = "paper_circle"
    radius: Number = Field(1.0, gt=0, description="Circle radius (paper: 1).")
    center: tuple[Number, Number] = Field((-1.0, 0.0), description="Centre (paper: (-1, 0)).")
    laps: Number = Field(1.0, gt=0, description="Turns made in one trial (paper: 1).")


class SampledReference(_Schema):
    """A reference given sample by sample: N rows of noutputs values, at t = dt ... N dt."""

    kind: Literal["samples"] = "samples"
    values: Matrix = Field(description="N x noutputs reference samples, y_ref at t = dt ... N dt.")

    @field_validator("values")
    @classmethod
    def _rectangular(cls, values: Matrix) -> Matrix:
        _shape(values)
        return values


Reference = Annotated[PaperCircle | SampledReference, Field(discriminator="kind")]


class Waypoint(_Schema):
    fraction: Number = Field(
        gt=0, lt=1, description="When: this fraction of the trial (N/4 = 0.25)."
    )
    position: list[Number] = Field(description="Output value y = C x to reach then (noutputs).")


class Collocation(_Schema):
    """Direct collocation (paper eq. 25), used by ``dc`` and by ILC's ``init: dc``."""

    waypoints: list[Waypoint] = Field(
        description="Outputs to pass through, at fractions of the trial (paper: N/4, N/2, 3N/4)."
    )
    terminal_state: list[Number] | None = Field(
        None, description="x_N; default: the zero state (at rest at the origin)."
    )
    solver: Literal["clarabel", "osqp", "scs"] = Field(
        "clarabel", description="cvxpy solver backend."
    )


class Signal(_Schema):
    """The name and unit of one input or output, for plots and tables."""

    name: str = Field(strict=True, min_length=1, max_length=40, description="Name (x, a_x, ...).")
    unit: str = Field("", strict=True, max_length=20, description="Unit (m, m/s^2, ...).")


class Signals(_Schema):
    """Names and units of the inputs and outputs; all optional."""

    inputs: list[Signal] | None = Field(None, description="One per input, in order.")
    outputs: list[Signal] | None = Field(None, description="One per output, in order.")
    planar: bool = Field(
        False,
        description="The two outputs are a position in a plane: draw the x-y path as well.",
    )


# One member per registered law (ilctrack.controllers.REGISTRY), chosen by `kind`.
Controller = Annotated[
    Union[tuple(spec.config for spec in REGISTRY.values())],  # noqa: UP007 - built at run time
    Field(discriminator="kind"),
]


class ExperimentConfig(_Schema):
    """One experiment: plant, nominal model, reference, controller."""

    # The folder is ".<stamp>-<name>-<n>.partial": 200 characters keep it within the
    # 255 bytes a file name may have on common file systems.
    name: str = Field(
        strict=True,
        pattern=r"^[A-Za-z0-9_.-]+$",
        max_length=200,
        description="Used in the result folder name (at most 200 characters).",
    )
    dt: Number = Field(gt=0, description="Sample time in s.")
    duration: Number = Field(gt=0, description="Trial length in s; N = duration / dt.")
    plant: LTIModel = Field(description="The ACTUAL system, continuous time.")
    nominal: NominalModel = Field(description="The model the controller believes (paper eq. 7-9).")
    x0: list[Number] | None = Field(None, description="Initial state; default zeros.")
    reference: Reference = Field(default_factory=PaperCircle, description="What to track.")
    input_limits: tuple[Number, Number] | None = Field(
        (-5.0, 5.0),
        description="[min, max] on every input: enforced by MPC and collocation, "
        "reported (max_abs_input, a warning) for learning laws.",
    )
    collocation: Collocation | None = Field(
        None, description="Direct collocation (paper eq. 25): needed by `dc` and `init: dc`."
    )
    signals: Signals = Field(default_factory=Signals, description="Names and units, for plots.")
    controller: Controller = Field(description="The controller and its parameters.")
    seed: Integer = Field(
        0, description="Random seed (recorded; no randomness in the paper setup)."
    )
    # What ilctrack.build.build_experiment made of this config, so that validation and the
    # run share one discretisation and one built problem.
    _built: object = PrivateAttr(None)

    def __eq__(self, other: object) -> bool:
        # The fields only: _built (a cache) refers back to this config.
        if not isinstance(other, ExperimentConfig):
            return NotImplemented
        return self.__dict__ == other.__dict__

    __hash__ = None  # a config holds lists: it is not hashable

    @field_validator("duration")
    @classmethod
    def _whole_steps(cls, duration: float, info: ValidationInfo) -> float:
        dt = info.data.get("dt")
        if dt is not None:
            steps = duration / dt
            if not math.isfinite(steps) or steps > MAX_STEPS + 0.5:
                raise ValueError(
                    f"duration / dt = {steps:.4g} steps; ilctrack runs at most {MAX_STEPS} "
                    "per trial: shorten duration or lengthen dt"
                )
            if abs(steps - round(steps)) > 1e-9 * max(1.0, steps) or round(steps) < 1:
                raise ValueError(
                    f"must be a whole multiple of dt = {dt}, got {duration} ({steps:g} steps)"
                )
        return duration

    @field_validator("nominal")
    @classmethod
    def _same_dims(cls, nominal: NominalModel, info: ValidationInfo) -> NominalModel:
        plant = info.data.get("plant")
        if plant is not None and nominal.dims() != plant.dims():
            differ = [
                f"nominal.{name} is {_size(getattr(nominal, name))}, "
                f"plant.{name} is {_size(getattr(plant, name))}"
                for name in ("A", "B", "C")
                if _size(getattr(nominal, name)) != _size(getattr(plant, name))
            ]
            raise ValueError(
                "must have the plant's dimensions (nstates, ninputs, noutputs) = "
                f"{plant.dims()}, got {nominal.dims()}: {'; '.join(differ)}"
            )
        return nominal

    @field_validator("input_limits")
    @classmethod
    def _ordered(cls, limits: tuple[float, float] | None) -> tuple[float, float] | None:
        if limits is not None and limits[0] > limits[1]:
            raise ValueError(f"min must not exceed max, got [{limits[0]}, {limits[1]}]")
        return limits

    @model_validator(mode="after")
    def _fits_together(self) -> ExperimentConfig:
        n, m, p = self.plant.dims()
        N = self.steps
        if self.x0 is not None and len(self.x0) != n:
            raise ValueError(f"x0: must have nstates = {n} entries, got {len(self.x0)}")
        ref = self.reference
        if isinstance(ref, PaperCircle) and p != 2:
            raise ValueError(f"reference: paper_circle needs noutputs = 2, the plant has {p}")
        if isinstance(ref, SampledReference):
            rows, cols = _shape(ref.values)
            if (rows, cols) != (N, p):
                raise ValueError(
                    f"reference.values: must be N x noutputs = {N}x{p}, got {rows}x{cols}"
                )
        ctrl = self.controller
        needs_collocation = ctrl.kind == "dc" or getattr(ctrl, "init", None) == "dc"
        if needs_collocation and self.collocation is None:
            what = "the dc controller" if ctrl.kind == "dc" else f"{ctrl.kind} with init: dc"
            raise ValueError(
                f"collocation: {what} needs a `collocation:` section (its waypoints, paper "
                "eq. 25); add one, or use init: zeros"
            )
        if needs_collocation:
            self._check_collocation()
        self._check_signals(m, p)
        return self

    def _check_signals(self, m: int, p: int) -> None:
        for field, want in (("inputs", m), ("outputs", p)):
            given = getattr(self.signals, field)
            if given is not None and len(given) != want:
                raise ValueError(
                    f"signals.{field}: must have {want} entries (one per {field[:-1]}), "
                    f"got {len(given)}"
                )
        if self.signals.planar and p != 2:
            raise ValueError(f"signals.planar: a planar path needs noutputs = 2, got {p}")

    def _check_collocation(self) -> None:
        n, _, p = self.plant.dims()
        N = self.steps
        col = self.collocation
        assert col is not None
        taken: dict[int, int] = {}
        for i, wp in enumerate(col.waypoints):
            if len(wp.position) != p:
                raise ValueError(
                    f"collocation.waypoints.{i}.position: must have noutputs = {p} entries, "
                    f"got {len(wp.position)}"
                )
            step = waypoint_steps([wp.fraction], N)[0]
            if not 0 < step < N:
                raise ValueError(
                    f"collocation.waypoints.{i}.fraction: {wp.fraction} of N = {N} rounds to "
                    f"step {step}, {'x0' if step == 0 else 'the terminal state'}: a waypoint "
                    "must fall strictly inside the trial"
                )
            if step in taken:
                raise ValueError(
                    f"collocation.waypoints.{i}.fraction: {wp.fraction} of N = {N} rounds to "
                    f"step {step}, as waypoint {taken[step]} does"
                )
            taken[step] = i
        if col.terminal_state is not None and len(col.terminal_state) != n:
            raise ValueError(
                f"collocation.terminal_state: must have nstates = {n} entries, "
                f"got {len(col.terminal_state)}"
            )

    @property
    def steps(self) -> int:
        """N, the samples in one trial."""
        return int(round(self.duration / self.dt))

    def initial_state(self) -> np.ndarray:
        n = self.plant.nstates
        return np.zeros(n) if self.x0 is None else np.asarray(self.x0, dtype=float)


def _size(matrix: list[list[float]]) -> str:
    return f"{len(matrix)}x{len(matrix[0])}"
