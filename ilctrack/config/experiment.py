"""Experiment configs: the schema. YAML in, typed objects out.

Structure is checked here (shapes, dimensions that must agree, names); numerical checks
on the built problem (discretisation, invertibility, weights, what a law can afford) run
in :func:`ilctrack.experiment.build.build_experiment`, which validation calls too. Errors name the
dotted field (``plant.B``) and the shapes involved. Each controller's section is the
``Config`` model of its own module under :mod:`ilctrack.controllers`.
"""

from __future__ import annotations

import math
import unicodedata
from typing import Annotated, Literal, Union

import numpy as np
from pydantic import (
    Discriminator,
    Field,
    PrivateAttr,
    Tag,
    ValidationInfo,
    field_validator,
    model_validator,
)

from ilctrack.config.schema import Integer, Levels, Matrix, Number, Schema
from ilctrack.controllers import REGISTRY
from ilctrack.core.collocation import waypoint_steps
from ilctrack.core.numerics import shape

_Schema = Schema
_shape = shape

# Limits that keep a valid config runnable: past these, arrays would not fit in memory.
MAX_STEPS = 1_000_000  # samples in one trial
MAX_STATES = 500  # states of a model (A is nstates x nstates)
MAX_SIGNALS = 100  # inputs or outputs of a model


class LTIModel(_Schema):
    """An LTI system in state space: continuous time dx/dt = A x + B u, y = C x (paper eq.
    5-6), discretised with a zero-order hold; or, with ``dt``, already discrete:
    x_{k+1} = A x_k + B u_k. ``D`` (direct feedthrough) may be given only as zeros: the
    signal convention measures y[k] one sample after u[k] acted (ilctrack.core.signals)."""

    kind: Literal["ss"] = "ss"
    A: Matrix = Field(description="State matrix, nstates x nstates.")
    B: Matrix = Field(description="Input matrix, nstates x ninputs.")
    C: Matrix = Field(description="Output matrix, noutputs x nstates.")
    D: Matrix | None = Field(None, description="Feedthrough, noutputs x ninputs: zeros only.")
    dt: Number | None = Field(
        None, gt=0, description="Sample time of a discrete-time model (must equal the config's)."
    )

    @field_validator("D")
    @classmethod
    def _no_feedthrough(cls, D: Matrix | None, info: ValidationInfo) -> Matrix | None:
        if D is None:
            return D
        rows, cols = _shape(D)
        B, C = info.data.get("B"), info.data.get("C")
        if B is not None and C is not None and (rows, cols) != (len(C), len(B[0])):
            raise ValueError(
                f"must be noutputs x ninputs = {len(C)}x{len(B[0])}, got {rows}x{cols}"
            )
        if any(v != 0 for row in D for v in row):
            raise ValueError(
                "direct feedthrough (D != 0) is not supported: ilctrack measures y[k] one "
                "sample after u[k] acted, so every law assumes a strictly proper model; add a "
                "one-sample delay to the model, or set D to zeros"
            )
        return D

    def state_space(self) -> tuple[Matrix, Matrix, Matrix]:
        return self.A, self.B, self.C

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


def _polynomial(value: list[float], field: str) -> list[float]:
    if not value:
        raise ValueError(f"{field}: must have at least one coefficient")
    return value


class TransferFunction(_Schema):
    """An LTI system as transfer functions, coefficients highest power first: SISO
    ``num: [1]``, ``den: [1, 2, 1]`` is 1 / (s^2 + 2 s + 1); MIMO ``num`` and ``den`` are
    noutputs x ninputs tables of coefficient lists. Continuous time (s), or discrete (z)
    with ``dt``. Realised in state space channel by channel (scipy.signal.tf2ss): not
    minimal for MIMO, but exact. Each channel must be strictly proper (degree of num below
    that of den): ilctrack measures y[k] one sample after u[k] acted."""

    kind: Literal["tf"]
    num: list[Number] | list[list[list[Number]]] = Field(description="Numerator(s).")
    den: list[Number] | list[list[list[Number]]] = Field(description="Denominator(s).")
    dt: Number | None = Field(
        None, gt=0, description="Sample time of a discrete-time model (must equal the config's)."
    )

    def _channels(self) -> list[list[tuple[list[float], list[float]]]]:
        siso = all(isinstance(v, float | int) for v in self.num)
        if siso != all(isinstance(v, float | int) for v in self.den):
            raise ValueError("num and den: both SISO lists or both noutputs x ninputs tables")
        if siso:
            return [[(list(self.num), list(self.den))]]
        if [len(r) for r in self.num] != [len(r) for r in self.den] or len(self.num) != len(
            self.den
        ):
            raise ValueError("num and den: must be tables of the same shape (noutputs x ninputs)")
        return [list(zip(rn, rd, strict=True)) for rn, rd in zip(self.num, self.den, strict=True)]

    @model_validator(mode="after")
    def _proper(self) -> TransferFunction:
        channels = self._channels()
        if len({len(r) for r in channels}) > 1:
            raise ValueError("num: every row must have ninputs entries")
        p, m = len(channels), len(channels[0])
        if p > MAX_SIGNALS or m > MAX_SIGNALS:
            raise ValueError(
                f"num: {p} outputs x {m} inputs; ilctrack takes at most {MAX_SIGNALS} of each"
            )
        # Count first, realise after: the realisation stacks one state per pole of every
        # non-zero channel, and A is nstates x nstates.
        states = self._realised_states()
        if states > MAX_STATES:
            raise ValueError(
                f"den: the realisation has {states} states (one per pole of every non-zero "
                f"channel); ilctrack takes at most {MAX_STATES}"
            )
        for i, row in enumerate(channels):
            for j, (num, den) in enumerate(row):
                num = _strip(num)
                den = _strip(den)
                if not den:
                    raise ValueError(f"den: channel ({i}, {j}) is zero")
                if num and len(num) >= len(den):
                    raise ValueError(
                        f"num: channel ({i}, {j}) is not strictly proper (degree {len(num) - 1} "
                        f"over {len(den) - 1}): ilctrack measures y[k] one sample after u[k]"
                    )
        return self

    def state_space(self) -> tuple[list, list, list]:
        """(A, B, C) of a realisation, channel by channel (states stacked)."""
        import scipy.signal

        channels = self._channels()
        p, m = len(channels), len(channels[0])
        blocks = []
        for i, row in enumerate(channels):
            for j, (num, den) in enumerate(row):
                num, den = _strip(num), _strip(den)
                if not num:
                    continue  # a zero channel adds no state
                A, B, C, _ = scipy.signal.tf2ss(num, den)
                blocks.append((i, j, A, B, C))
        n = sum(len(b[2]) for b in blocks)
        A_all, B_all, C_all = np.zeros((n, n)), np.zeros((n, m)), np.zeros((p, n))
        at = 0
        for i, j, A, B, C in blocks:
            k = len(A)
            A_all[at : at + k, at : at + k] = A
            B_all[at : at + k, j] = B[:, 0]
            C_all[i, at : at + k] = C[0]
            at += k
        if n == 0:  # every channel zero: one dummy state that nothing reaches
            A_all, B_all, C_all = np.zeros((1, 1)), np.zeros((1, m)), np.zeros((p, 1))
        return A_all.tolist(), B_all.tolist(), C_all.tolist()

    def _realised_states(self) -> int:
        """States of :meth:`state_space`'s realisation, counted without building it:
        the degree of den for every channel whose num is not zero (at least one)."""
        total = 0
        for row in self._channels():
            for num, den in row:
                if _strip(num):
                    total += max(0, len(_strip(den)) - 1)
        return max(total, 1)

    @property
    def nstates(self) -> int:
        return self._realised_states()

    @property
    def ninputs(self) -> int:
        return len(self._channels()[0])

    @property
    def noutputs(self) -> int:
        return len(self._channels())

    def dims(self) -> tuple[int, int, int]:
        return self.nstates, self.ninputs, self.noutputs


def _strip(coefficients: list[float]) -> list[float]:
    """Coefficients without leading zeros ([0, 1, 2] is s + 2)."""
    out = list(coefficients)
    while out and out[0] == 0:
        out.pop(0)
    return out


class OdeEquations(_Schema):
    """A nonlinear (or linear) system as equations: dx/dt = f(x, u, p), y = h(x, p), with
    named states, inputs and parameters. Each entry of ``dynamics`` and ``outputs`` is an
    expression in a whitelist grammar (ilctrack.core.expressions: numbers, the declared
    names, + - * / **, parentheses, sin cos tan exp log sqrt tanh abs sign atan2 min max),
    parsed, never evaluated as code. The input is held over each sample (zero-order hold)
    and integrated by RK4 (ilctrack.core.nonlinear); a model that is linear (f = A x + B u,
    h = C x) is the LTI model of its Jacobians, discretised exactly like ``kind: ss``."""

    kind: Literal["ode"] = "ode"
    states: list[str] = Field(min_length=1, description="State names, in the order of x0.")
    inputs: list[str] = Field(min_length=1, description="Input names (u).")
    parameters: dict[str, Number] = Field(
        default_factory=dict, description="Parameter names and values, usable in expressions."
    )
    definitions: dict[str, str | Number] = Field(
        default_factory=dict,
        description="Named intermediate expressions, in order (each may use the names "
        "before it); usable in dynamics and outputs.",
    )
    dynamics: dict[str, str | Number] = Field(
        description="dx/dt: one expression per state, keyed by the state's name."
    )
    outputs: dict[str, str | Number] = Field(
        description="y: one expression per output (of states and parameters), keyed by a name."
    )
    substeps: Integer | None = Field(
        None,
        ge=1,
        le=1000,
        description="RK4 substeps per sample; default: enough that |df/dx| dt / substeps "
        "<= 0.02 at x0.",
    )
    compile: bool = Field(
        False,
        description="Compile the model's single RK4 step, its Jacobians and the outputs to "
        "native code (CasADi's C code generator and gcc; a trial calls the compiled step N "
        "times) for faster simulation and linearisation, with results equal to the "
        "interpreted ones to rounding. The library is cached under $XDG_CACHE_HOME/ilctrack "
        "(or ~/.cache/ilctrack; $ILCTRACK_CACHE_DIR overrides), so only the first run "
        "compiles (seconds). Needs gcc. Ignored for a linear model (discretised exactly).",
    )
    _model: object = PrivateAttr(None)  # the parsed OdeModel, made by _parses

    def __eq__(self, other: object) -> bool:
        # The fields only: _model (derived from them) is a new object per validation.
        if not isinstance(other, OdeEquations):
            return NotImplemented
        return type(self) is type(other) and self.__dict__ == other.__dict__

    __hash__ = None  # a model holds mappings: it is not hashable

    @model_validator(mode="after")
    def _parses(self) -> OdeEquations:
        from ilctrack.core.nonlinear import OdeModel

        if len(self.states) > MAX_STATES:
            raise ValueError(f"states: has {len(self.states)}; ilctrack takes at most {MAX_STATES}")
        for part, names in (("inputs", self.inputs), ("outputs", list(self.outputs))):
            if len(names) > MAX_SIGNALS:
                raise ValueError(f"{part}: has {len(names)}; ilctrack takes at most {MAX_SIGNALS}")
        if self.compile:
            from ilctrack.core.nonlinear import NO_COMPILER
            from ilctrack.core.nonlinear_mpc import jit_compiler

            if jit_compiler() is None:
                raise ValueError(NO_COMPILER)
        self._model = OdeModel.from_expressions(
            states=self.states,
            inputs=self.inputs,
            parameters=self.parameters,
            dynamics=self.dynamics,
            outputs=self.outputs,
            definitions=self.definitions,
            field="",
        )
        return self

    def ode_model(self):
        """The parsed :class:`ilctrack.core.nonlinear.OdeModel`."""
        return self._model

    @property
    def dt(self) -> None:
        return None  # always continuous time

    @property
    def nstates(self) -> int:
        return len(self.states)

    @property
    def ninputs(self) -> int:
        return len(self.inputs)

    @property
    def noutputs(self) -> int:
        return len(self.outputs)

    def dims(self) -> tuple[int, int, int]:
        return self.nstates, self.ninputs, self.noutputs


def _model_kind(value: object) -> str:
    if isinstance(value, dict):
        return value.get("kind", "ss")
    return getattr(value, "kind", "ss")


# A model: state space (kind: ss, the default), transfer functions (kind: tf) or
# equations (kind: ode).
Model = Annotated[
    Annotated[LTIModel, Tag("ss")]
    | Annotated[TransferFunction, Tag("tf")]
    | Annotated[OdeEquations, Tag("ode")],
    Discriminator(_model_kind),
]


class _Held(_Schema):
    representation: Literal["auto", "lifted", "operator"] = Field(
        "auto",
        description="How G_nominal is held: lifted (the dense matrix, up to 4000 rows or "
        "columns), operator (simulations, any N), auto (whichever is faster for what the "
        "law does with G, by the crossover measured in benchmarks/bench.py: dense up to "
        "N max(ninputs, noutputs) = 400 rows for ilc_qp's G^-1 e, 600 for ilc_norm_optimal, "
        "1000 for ilc_gradient, simulated above; dense while it fits for the rest).",
    )


class NominalModel(LTIModel, _Held):
    """The model the controller believes, in state space, and how its lifted G (eq. 17) is
    held."""


class NominalTransferFunction(TransferFunction, _Held):
    """The model the controller believes, as transfer functions, and how its G is held."""


class NominalOdeEquations(OdeEquations, _Held):
    """The model the controller believes, as equations, and how its G is held (for a
    nonlinear model: the G of its linearisation along a trajectory)."""


NominalModelKind = Annotated[
    Annotated[NominalModel, Tag("ss")]
    | Annotated[NominalTransferFunction, Tag("tf")]
    | Annotated[NominalOdeEquations, Tag("ode")],
    Discriminator(_model_kind),
]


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


class CsvReference(_Schema):
    """A reference read from a CSV file: a header ``t,<one column per output>``, then rows.
    The times must be dt, 2 dt, ..., N dt, unless ``resample`` interpolates (linearly) onto
    them. A relative path is relative to the config file."""

    kind: Literal["csv"] = "csv"
    path: str = Field(strict=True, min_length=1, description="The CSV file.")
    resample: bool = Field(False, description="Interpolate the file's samples onto dt ... N dt.")


class FigureEight(_Schema):
    """A figure eight (a Gerono lemniscate) x = cx + ax sin(theta), y = cy + ay sin(2 theta) / 2,
    with the paper's smooth timing theta(t) = 2 pi laps (3 s^2 - 2 s^3), s = t / duration: it
    starts and ends at rest at the centre. Two outputs."""

    kind: Literal["figure_eight"] = "figure_eight"
    amplitude: tuple[Number, Number] = Field((1.0, 1.0), description="(ax, ay).")
    center: tuple[Number, Number] = Field((0.0, 0.0), description="(cx, cy).")
    laps: Number = Field(1.0, gt=0, description="Times round the eight in one trial.")


class WaypointPath(_Schema):
    """Straight segments through ``points`` (each noutputs values; the first is where the
    trial starts), each travelled with minimum-jerk timing s(tau) = 10 tau^3 - 15 tau^4 +
    6 tau^5, so the path starts and stops at rest at every point. ``times``: when each point
    is reached (from 0 to duration, increasing); default evenly spaced."""

    kind: Literal["waypoints"] = "waypoints"
    points: Matrix = Field(description="Points to pass, each noutputs values; at least two.")
    times: list[Number] | None = Field(
        None, description="Arrival time of each point in s (0 ... duration); default even."
    )

    @field_validator("points")
    @classmethod
    def _two_or_more(cls, points: Matrix) -> Matrix:
        rows, _ = _shape(points)
        if rows < 2:
            raise ValueError(f"needs at least two points, got {rows}")
        return points


Reference = Annotated[
    PaperCircle | SampledReference | CsvReference | FigureEight | WaypointPath,
    Field(discriminator="kind"),
]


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
    solver: Literal["direct", "clarabel", "osqp", "scs"] = Field(
        "direct",
        description="direct: the minimum-norm KKT solve, DAQP when an input limit is active "
        "(no cvxpy); clarabel, osqp, scs: the problem modelled in cvxpy on that backend "
        "(the reference).",
    )


# Characters a signal name or unit may not hold: it heads a CSV column (issued inputs,
# measured trials, exported trials), so no separator or quote, and it is printed and
# plotted as one line of text, so no control, format (bidi) or line-separator character.
_NOT_IN_NAMES = set(",\"'`")


def _plain_text(text: str) -> str:
    for char in text:
        category = unicodedata.category(char)
        if char in _NOT_IN_NAMES or category[0] == "C" or category in ("Zl", "Zp"):
            raise ValueError(
                f"may not hold {ascii(char)} (no commas, quotes, control or line-break "
                "characters: it heads a CSV column)"
            )
    if text != text.strip():
        raise ValueError("may not start or end with a space")
    return text


class Signal(_Schema):
    """The name and unit of one input or output, for plots and tables. Plain text: no
    commas, quotes or control characters (names head CSV columns); ``$`` is drawn as
    itself, not as matplotlib mathtext."""

    name: str = Field(strict=True, min_length=1, max_length=40, description="Name (x, a_x, ...).")
    unit: str = Field("", strict=True, max_length=20, description="Unit (m, m/s^2, ...).")

    @field_validator("name", "unit")
    @classmethod
    def _plain(cls, text: str) -> str:
        return _plain_text(text)


class Signals(_Schema):
    """Names and units of the inputs and outputs; all optional."""

    inputs: list[Signal] | None = Field(None, description="One per input, in order.")
    outputs: list[Signal] | None = Field(None, description="One per output, in order.")
    planar: bool = Field(
        False,
        description="The two outputs are a position in a plane: draw the x-y path as well.",
    )


class MeasurementNoise(_Schema):
    """White Gaussian noise added to every measured output sample."""

    sigma: Levels = Field(description="Standard deviation: one number or one per output.")


class RepeatingDisturbance(_Schema):
    """A disturbance that is the same in every trial, added at the input or the output.

    constant: ``value``; sinusoid: ``amplitude sin(2 pi frequency_hz t + phase)`` at the
    sample times of the signal it is added to (t_u for inputs, t_y for outputs, see
    :mod:`ilctrack.core.signals`); samples: an N x channels CSV file (no header, comma
    separated; a relative path is relative to the config file, as for ``reference.path``)."""

    at: Literal["input", "output"] = Field("output", description="Where it enters.")
    kind: Literal["constant", "sinusoid", "samples"] = Field(description="Its shape.")
    value: Levels = Field(0.0, description="constant: the level (one or one per channel).")
    amplitude: Levels = Field(0.0, description="sinusoid: amplitude (one or one per channel).")
    frequency_hz: Number = Field(0.0, ge=0, description="sinusoid: frequency in Hz.")
    phase: Number = Field(0.0, description="sinusoid: phase in rad.")
    file: str | None = Field(
        None,
        description="samples: the CSV file, N rows x channels; a relative path is relative "
        "to the config file.",
    )

    @model_validator(mode="after")
    def _has_its_data(self) -> RepeatingDisturbance:
        if self.kind == "samples" and self.file is None:
            raise ValueError("file: kind samples needs a CSV file")
        if self.kind != "samples" and self.file is not None:
            raise ValueError(f"file: only kind samples reads a file, kind is {self.kind}")
        return self


class TrialVaryingDisturbance(_Schema):
    """A disturbance drawn afresh in every trial: white Gaussian at every sample."""

    at: Literal["input", "output"] = Field("input", description="Where it enters.")
    sigma: Levels = Field(description="Standard deviation: one number or one per channel.")


class InitialStateVariation(_Schema):
    """Each trial starts at x0 + a fresh Gaussian offset."""

    sigma: Levels = Field(description="Standard deviation: one number or one per state.")


class Disturbance(_Schema):
    """What the actual plant does that no model says: noise and disturbances, drawn from
    a numpy Generator seeded with the config's ``seed``. Only the trial source
    (:mod:`ilctrack.experiment.plant`) applies them; no law knows of them."""

    measurement_noise: MeasurementNoise | None = Field(None, description="Noise on y.")
    repeating: RepeatingDisturbance | None = Field(
        None, description="Disturbance repeating every trial."
    )
    trial_varying: TrialVaryingDisturbance | None = Field(
        None, description="Disturbance drawn afresh each trial."
    )
    initial_state: InitialStateVariation | None = Field(
        None, description="Initial-state variation across trials."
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
    plant: Model | None = Field(
        None,
        description="The ACTUAL system, continuous time; null for a config used only to "
        "learn on a real machine (`ilctrack learn`), which runs no simulation.",
    )
    nominal: NominalModelKind = Field(
        description="The model the controller believes (paper eq. 7-9)."
    )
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
    disturbance: Disturbance | None = Field(
        None, description="Noise and disturbances on the actual plant (default: none)."
    )
    seed: Integer = Field(
        0,
        ge=0,
        le=2**64 - 1,
        description="Seed of the disturbance's random numbers (recorded; no randomness "
        "in the paper setup).",
    )
    # What ilctrack.experiment.build.build_experiment made of this config, so that validation
    # and the run share one discretisation and one built problem.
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
    def _same_dims(cls, nominal: Model, info: ValidationInfo) -> Model:
        # The plant may have states the nominal model lacks (unmodelled dynamics); inputs
        # and outputs must be the same. With x0 given, the state counts must agree too.
        plant = info.data.get("plant")
        if plant is None:
            return nominal
        if nominal.dims()[1:] != plant.dims()[1:]:
            sizes = {"plant": _sizes(plant), "nominal": _sizes(nominal)}
            differ = [
                f"nominal.{name} is {sizes['nominal'][name]}, "
                f"plant.{name} is {sizes['plant'][name]}"
                for name in ("A", "B", "C")
                if sizes["nominal"][name] != sizes["plant"][name]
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
        n, m, p = self.model_dims()
        N = self.steps
        if self.x0 is not None and len(self.x0) != n:
            raise ValueError(f"x0: must have nstates = {_entries(n)}, got {len(self.x0)}")
        if self.x0 is not None and self.plant is not None and self.plant.nstates != n:
            raise ValueError(
                f"x0: the plant has nstates = {self.plant.nstates} and the nominal model {n}; "
                "one x0 cannot start both: leave x0 out (both start at rest)"
            )
        ref = self.reference
        if isinstance(ref, PaperCircle) and p != 2:
            raise ValueError(f"reference: paper_circle needs noutputs = 2, the plant has {p}")
        if isinstance(ref, FigureEight) and p != 2:
            raise ValueError(f"reference: figure_eight needs noutputs = 2, the model has {p}")
        if isinstance(ref, WaypointPath):
            self._check_waypoint_path(ref, p)
        if isinstance(ref, SampledReference):
            rows, cols = _shape(ref.values)
            if (rows, cols) != (N, p):
                raise ValueError(
                    f"reference.values: must be N x noutputs = {N}x{p}, got {rows}x{cols}"
                )
        ctrl = self.controller
        what = ctrl.collocation_use()
        needs_collocation = what is not None
        if needs_collocation and self.collocation is None:
            raise ValueError(
                f"collocation: {what} needs a `collocation:` section (its waypoints, paper "
                "eq. 25); add one, or use init: zeros"
            )
        if needs_collocation:
            self._check_collocation()
        self._check_signals(m, p)
        self._check_disturbance(n, m, p)
        return self

    def _check_waypoint_path(self, ref: WaypointPath, p: int) -> None:
        rows, cols = _shape(ref.points)
        if cols != p:
            raise ValueError(
                f"reference.points: each point needs noutputs = {_entries(p)}, got {cols}"
            )
        if ref.times is not None:
            times = ref.times
            if len(times) != rows:
                raise ValueError(
                    f"reference.times: must have {_entries(rows)} (one per point), got {len(times)}"
                )
            if times[0] != 0 or abs(times[-1] - self.duration) > 1e-9 * self.duration:
                raise ValueError(
                    f"reference.times: must run from 0 to duration = {self.duration:g}, "
                    f"got {times[0]:g} ... {times[-1]:g}"
                )
            if any(b <= a for a, b in zip(times, times[1:], strict=False)):
                raise ValueError("reference.times: must increase")

    def _check_disturbance(self, n: int, m: int, p: int) -> None:
        d = self.disturbance
        if d is None:
            return
        width = {"input": m, "output": p}
        checks = []
        if d.measurement_noise is not None:
            checks.append(("measurement_noise.sigma", d.measurement_noise.sigma, p, "output"))
        if d.repeating is not None:
            w = width[d.repeating.at]
            checks += [
                ("repeating.value", d.repeating.value, w, d.repeating.at),
                ("repeating.amplitude", d.repeating.amplitude, w, d.repeating.at),
            ]
        if d.trial_varying is not None:
            at = d.trial_varying.at
            checks.append(("trial_varying.sigma", d.trial_varying.sigma, width[at], at))
        if d.initial_state is not None:
            checks.append(("initial_state.sigma", d.initial_state.sigma, n, "state"))
        for name, levels, want, what in checks:
            values = levels if isinstance(levels, list) else [levels]
            if isinstance(levels, list) and len(levels) != want:
                raise ValueError(
                    f"disturbance.{name}: must be one number or one per {what} ({want}), "
                    f"got {len(levels)}"
                )
            if name.endswith("sigma") and any(v < 0 for v in values):
                raise ValueError(f"disturbance.{name}: a standard deviation must be >= 0")

    def _check_signals(self, m: int, p: int) -> None:
        for field, want in (("inputs", m), ("outputs", p)):
            given = getattr(self.signals, field)
            if given is not None and len(given) != want:
                raise ValueError(
                    f"signals.{field}: must have {_entries(want)} (one per {field[:-1]}), "
                    f"got {len(given)}"
                )
        if self.signals.planar and p != 2:
            raise ValueError(f"signals.planar: a planar path needs noutputs = 2, got {p}")

    def _check_collocation(self) -> None:
        n, _, p = self.model_dims()
        N = self.steps
        col = self.collocation
        assert col is not None
        taken: dict[int, int] = {}
        for i, wp in enumerate(col.waypoints):
            if len(wp.position) != p:
                raise ValueError(
                    f"collocation.waypoints.{i}.position: must have noutputs = {_entries(p)}, "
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
                f"collocation.terminal_state: must have nstates = {_entries(n)}, "
                f"got {len(col.terminal_state)}"
            )

    def model_dims(self) -> tuple[int, int, int]:
        """(nstates, ninputs, noutputs), shared by the plant and the nominal model."""
        return self.nominal.dims()

    @property
    def steps(self) -> int:
        """N, the samples in one trial."""
        return int(round(self.duration / self.dt))

    def initial_state(self) -> np.ndarray:
        """x0 of the nominal model (and of the plant, which then has as many states)."""
        n = self.nominal.nstates
        return np.zeros(n) if self.x0 is None else np.asarray(self.x0, dtype=float)

    def plant_initial_state(self) -> np.ndarray:
        """x0 of the plant: the given x0, or zeros of the plant's own size."""
        assert self.plant is not None
        return self.initial_state() if self.x0 is not None else np.zeros(self.plant.nstates)


def _entries(n: int) -> str:
    return f"{n} entry" if n == 1 else f"{n} entries"


def _sizes(model) -> dict[str, str]:
    """The sizes of A, B and C (of the linearisation, for kind: ode)."""
    n, m, p = model.dims()
    return {"A": f"{n}x{n}", "B": f"{n}x{m}", "C": f"{p}x{n}"}
