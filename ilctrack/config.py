"""Experiment configs: YAML in, typed and validated objects out.

Everything a run needs is checked here, at the edge; code further in trusts these
objects. Errors name the dotted field (``plant.B``) and the shapes involved.
"""

from __future__ import annotations

import math
import warnings
from typing import TYPE_CHECKING, Annotated, Literal

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationInfo,
    field_validator,
    model_validator,
)

if TYPE_CHECKING:
    from ilctrack.models import DiscreteStateSpace

# Strict: YAML's `true` is not the number 1, and `2.5` or "10" is not an integer.
Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Integer = Annotated[int, Field(strict=True)]
Matrix = list[list[Number]]


def _weight_form(value: object) -> str:
    return "matrix" if isinstance(value, list) else "number"


# A weight: a scalar s meaning s * I, or a full (symmetric, PSD) matrix. The form is
# chosen by the value's type, so a bad weight gets the one error of the form it tried.
Weight = Annotated[
    Annotated[Number, Tag("number")] | Annotated[Matrix, Tag("matrix")],
    Discriminator(_weight_form),
]

# Limits that keep a valid config runnable: past these, arrays would not fit in memory.
MAX_STEPS = 1_000_000  # samples in one trial
MAX_LIFTED = 4_000  # rows or columns of a lifted G (N noutputs x N ninputs), 128 MB
# C B_d with a larger condition number is treated as singular (G_nominal is then too).
MAX_CONDITION = 1e12

SolverName = Literal["clarabel", "osqp", "scs"]


def _norm_as_text(value: object) -> object:
    # YAML reads `norm: 2` as an integer; the norm is a name.
    return str(value) if isinstance(value, int) and not isinstance(value, bool) else value


NormName = Annotated[Literal["inf", "2", "rms"], BeforeValidator(_norm_as_text)]


class _Schema(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _shape(matrix: list[list[float]]) -> tuple[int, int]:
    rows = len(matrix)
    cols = {len(row) for row in matrix}
    if rows == 0 or cols == {0}:
        raise ValueError("must be a non-empty matrix (a list of rows)")
    if len(cols) > 1:
        raise ValueError(f"rows have different lengths {sorted(cols)}: a matrix needs equal rows")
    return rows, cols.pop()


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
        return A

    @field_validator("B")
    @classmethod
    def _fits_A(cls, B: Matrix, info: ValidationInfo) -> Matrix:
        rows, cols = _shape(B)
        if "A" in info.data and rows != len(info.data["A"]):
            n = len(info.data["A"])
            raise ValueError(f"must have nstates = {n} rows to fit A ({n}x{n}), got {rows}x{cols}")
        return B

    @field_validator("C")
    @classmethod
    def _fits_A_columns(cls, C: Matrix, info: ValidationInfo) -> Matrix:
        rows, cols = _shape(C)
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


PAPER_WAYPOINTS = (
    Waypoint(fraction=0.25, position=[-1.0, 1.0]),
    Waypoint(fraction=0.5, position=[-2.0, 0.0]),
    # The paper's text prints (1, -1) once; eq. 25 and the circle say (-1, -1).
    Waypoint(fraction=0.75, position=[-1.0, -1.0]),
)


class Collocation(_Schema):
    """Direct collocation (paper eq. 25), used by ``dc`` and by ILC's ``init: dc``."""

    waypoints: list[Waypoint] = Field(
        default=list(PAPER_WAYPOINTS),
        description="Outputs to pass through, at fractions of the trial (paper: N/4, N/2, 3N/4).",
    )
    terminal_state: list[Number] | None = Field(
        None, description="x_N; default: the zero state (at rest at the origin)."
    )
    solver: SolverName = Field("clarabel", description="cvxpy solver backend.")


class _Scored(_Schema):
    tolerance: Number = Field(0.01, gt=0, description="Converged when norm(e) < tolerance.")
    norm: NormName = Field(
        "inf", description="Error norm: inf (max |e| over samples and axes), 2 or rms."
    )


class _Learning(_Scored):
    init: Literal["dc", "zeros"] = Field("dc", description="Input of trial 0.")
    max_iterations: Integer = Field(
        50, ge=0, description="Most learning updates (trials after the first)."
    )
    divergence_factor: Number = Field(
        1e6, gt=1, description="Diverged when norm(e) > this times the first trial's norm(e)."
    )


class MPCController(_Scored):
    """Receding-horizon MPC on the nominal model (paper eq. 19-24)."""

    kind: Literal["mpc"] = "mpc"
    horizon: Integer = Field(20, ge=1, description="Prediction horizon in steps.")
    iterations: Integer = Field(10, ge=1, description="How often the task is repeated.")
    Q: Weight = Field(10.0, description="Output-error weight (noutputs x noutputs), eq. 21.")
    R: Weight = Field(0.1, description="Input weight (ninputs x ninputs), eq. 22.")
    solver: SolverName = Field("clarabel", description="cvxpy solver backend.")


class DCController(_Scored):
    """Direct collocation alone, run once open loop on the plant (paper eq. 25)."""

    kind: Literal["dc"] = "dc"


class ILCQPController(_Learning):
    """ILC with du = argmin du^T du s.t. G_nominal du = e_k (paper eq. 26-31)."""

    kind: Literal["ilc_qp"] = "ilc_qp"
    solver: SolverName = Field("clarabel", description="cvxpy solver backend.")


class ILCLQRController(_Learning):
    """ILC with du = -K e_k, K the LQR gain of A = I, B = -G_nominal (paper eq. 32-36)."""

    kind: Literal["ilc_lqr"] = "ilc_lqr"
    Q: Weight = Field(
        10.0, description="Error weight: scalar, per sample (p x p) or lifted (Np x Np)."
    )
    R: Weight = Field(0.1, description="Input-change weight: scalar, m x m or lifted (Nm x Nm).")


class ILCMFController(_Learning):
    """Model-free ILC: adjoint by a time-reversed trial, Barzilai-Borwein step (eq. 37-43)."""

    kind: Literal["ilc_mf"] = "ilc_mf"
    max_iterations: Integer = Field(200, ge=0, description="Most learning updates.")
    initial_step: Number = Field(
        0.01, gt=0, description="alpha on the first update and when BB fails (eq. 43)."
    )
    step_difference: Literal["input", "error"] = Field(
        "input",
        description="BB difference of eq. 42: input (u_k - u_{k-1}, correct) "
        "or error (e_k - e_{k-1}, as printed; diverges on the paper's setup).",
    )
    adjoint: Literal["reversed_trial", "per_channel"] = Field(
        "reversed_trial",
        description="reversed_trial: tau G tau e from one trial (eq. 39; equals G^T e when "
        "every Markov parameter is symmetric); per_channel: G^T e for any plant, from "
        "ninputs * noutputs trials.",
    )


Controller = Annotated[
    MPCController | DCController | ILCQPController | ILCLQRController | ILCMFController,
    Field(discriminator="kind"),
]


class ExperimentConfig(_Schema):
    """One experiment: plant, nominal model, reference, controller."""

    name: str = Field(
        strict=True, pattern=r"^[A-Za-z0-9_.-]+$", description="Used in the result folder name."
    )
    dt: Number = Field(gt=0, description="Sample time in s.")
    duration: Number = Field(gt=0, description="Trial length in s; N = duration / dt.")
    plant: LTIModel = Field(description="The ACTUAL system, continuous time.")
    nominal: LTIModel = Field(description="The model the controller believes (paper eq. 7-9).")
    x0: list[Number] | None = Field(None, description="Initial state; default zeros.")
    reference: Reference = Field(default_factory=PaperCircle, description="What to track.")
    input_limits: tuple[Number, Number] | None = Field(
        (-5.0, 5.0), description="[min, max] on every input, for MPC and collocation."
    )
    collocation: Collocation = Field(default_factory=Collocation, description="Direct collocation.")
    controller: Controller = Field(description="The controller and its parameters.")
    seed: Integer = Field(
        0, description="Random seed (recorded; no randomness in the paper setup)."
    )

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
    def _same_dims(cls, nominal: LTIModel, info: ValidationInfo) -> LTIModel:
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
        # Every controller and the plant run on the ZOH discretisation (paper eq. 11-12).
        _discretize(self.plant, self.dt, "plant")
        nominal = _discretize(self.nominal, self.dt, "nominal")
        ctrl = self.controller
        if isinstance(ctrl, MPCController):
            if ctrl.horizon > N:
                raise ValueError(
                    f"controller.horizon: {ctrl.horizon} steps exceeds the trial, N = {N}"
                )
            _check_weight(ctrl.Q, (p,), "controller.Q")
            _check_weight(ctrl.R, (m,), "controller.R")
        if isinstance(ctrl, ILCLQRController):
            _check_weight(ctrl.Q, (p, N * p), "controller.Q")
            _check_weight(ctrl.R, (m, N * m), "controller.R")
            if not _positive_definite(ctrl.Q):
                # eq. 33-36: A = I puts every mode on the unit circle, so the Riccati
                # equation has a stabilising solution only if Q observes all of them.
                raise ValueError(
                    "controller.Q: ILC-LQR needs Q positive definite: its Riccati equation "
                    "(eq. 33-36, A = I) has no stabilising solution otherwise"
                )
        if isinstance(ctrl, ILCQPController | ILCLQRController):
            square = isinstance(ctrl, ILCLQRController)
            _check_lifted(self, nominal, ctrl.kind, square, field="controller.kind")
        if isinstance(ctrl, ILCMFController) and m != p:
            raise ValueError(
                f"controller.kind: ilc_mf runs the plant on its own error, so it needs "
                f"ninputs = noutputs, got {m} inputs and {p} outputs"
            )
        if isinstance(ctrl, DCController) or getattr(ctrl, "init", None) == "dc":
            self._check_collocation()
        return self

    def _check_collocation(self) -> None:
        n, _, p = self.plant.dims()
        N = self.steps
        col = self.collocation
        taken: dict[int, int] = {}
        for i, wp in enumerate(col.waypoints):
            if len(wp.position) != p:
                raise ValueError(
                    f"collocation.waypoints.{i}.position: must have noutputs = {p} entries, "
                    f"got {len(wp.position)}"
                )
            # the step of waypoint_steps() in controllers/collocation.py
            step = int(round(wp.fraction * N))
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


def _discretize(model: LTIModel, dt: float, field: str) -> DiscreteStateSpace:
    """The ZOH discretisation of ``model``, refused when it does not fit in floats."""
    from ilctrack.models import StateSpace  # models.py is numerical code; keep it lazy

    A, B, C = (np.asarray(M, dtype=float) for M in (model.A, model.B, model.C))
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        try:
            discrete = StateSpace(A=A, B=B, C=C).discretize(dt)
        except (ArithmeticError, ValueError, np.linalg.LinAlgError):
            discrete = None
    if discrete is None or not (np.isfinite(discrete.A).all() and np.isfinite(discrete.B).all()):
        scale_A, scale_B = (float(np.abs(M).max()) * dt for M in (A, B))
        raise ValueError(
            f"{field}.{'A' if scale_A >= scale_B else 'B'}: the zero-order-hold "
            f"discretisation at dt = {dt} overflows (|A dt| up to {scale_A:.3g}, |B dt| up to "
            f"{scale_B:.3g}: exp([A B; 0 0] dt) is not finite); scale the model or shorten dt"
        )
    return discrete


def _finite_lifted(model: DiscreteStateSpace, N: int, field: str) -> np.ndarray:
    """The Markov parameters C A^k B, k < N (the blocks of the lifted G, eq. 17)."""
    with np.errstate(all="ignore"):
        markov = model.markov_parameters(N)
    if not np.isfinite(markov).all():
        k = int(np.argmax(~np.isfinite(markov).reshape(N, -1).all(axis=1)))
        raise ValueError(
            f"{field}.A: the lifted model G overflows: C A^k B is not a finite number "
            f"from k = {k} on (N = {N}); shorten the trial or scale the model"
        )
    return markov


def _check_lifted(
    cfg: ExperimentConfig, nominal: DiscreteStateSpace, law: str, square: bool, field: str
) -> None:
    """What a law built on G_nominal (eq. 17) needs: G fits in memory, is finite and has
    full row rank (``square``: is invertible). G is block lower triangular with C B_d on
    its diagonal, so its rank is decided by C B_d, the first Markov parameter."""
    _, m, p = cfg.nominal.dims()
    N = cfg.steps
    if square and m != p:
        raise ValueError(
            f"{field}: {law} needs G_nominal square, ninputs = noutputs, "
            f"got {m} inputs and {p} outputs"
        )
    if m < p:
        raise ValueError(
            f"{field}: {law} solves G_nominal du = e, which needs ninputs >= noutputs, "
            f"got {m} inputs and {p} outputs"
        )
    if N * max(m, p) > MAX_LIFTED:
        raise ValueError(
            f"duration: {law} builds the lifted G_nominal, (N noutputs) x (N ninputs) = "
            f"{N * p}x{N * m} for N = {N}; at most {MAX_LIFTED} rows and columns: "
            "shorten duration or lengthen dt"
        )
    markov = _finite_lifted(nominal, N, "nominal")
    _check_first_markov(markov[0], cfg.dt, law)


def _check_first_markov(D: np.ndarray, dt: float, law: str) -> None:
    """C B_d must be invertible (square) or of full row rank, to a condition number of
    MAX_CONDITION."""
    p, m = D.shape
    sigma = np.linalg.svd(D, compute_uv=False)
    if sigma[0] > 0 and sigma[-1] > sigma[0] / MAX_CONDITION:
        return
    condition = sigma[0] / sigma[-1] if sigma[-1] > 0 else math.inf
    weak = [i for i in range(p) if not np.any(np.abs(D[i]) > sigma[0] / MAX_CONDITION)]
    if sigma[0] == 0:
        where, why = "nominal.B", "no output responds to any input within one step (C B_d = 0)"
    elif weak:
        where = "nominal.C"
        why = (
            f"output {weak[0]} (row {weak[0]} of C) responds to the inputs within one step "
            f"not at all or {MAX_CONDITION:.0e} times less than the others: an output the "
            f"inputs cannot reach, or a relative degree too high for dt = {dt}"
        )
    else:
        where = "nominal.B"
        why = "the inputs move the outputs along fewer than noutputs directions"
    need = "invertible" if m == p else f"of full row rank ({p})"
    raise ValueError(
        f"{where}: C B_d, the nominal model's first Markov parameter at dt = {dt}, is "
        f"singular ({p}x{m}, condition number {condition:.3g}): {why}; {law} needs it {need}"
    )


def require_invertible_nominal(cfg: ExperimentConfig) -> None:
    """Refuse a config whose G_nominal cannot be inverted, for the criterion of eq. 47,
    ||I - G_actual G_nominal^{-1}|| < 1 (``ilctrack check-contraction``).

    Raises ValueError("dotted.field: problem"), like the schema's own checks, when
    ninputs != noutputs, when C B_d of the nominal model is singular, when a lifted G
    would not fit in memory or when G_actual or G_nominal overflows.
    """
    nominal = _discretize(cfg.nominal, cfg.dt, "nominal")
    _check_lifted(cfg, nominal, "check-contraction", square=True, field="nominal.B")
    _finite_lifted(_discretize(cfg.plant, cfg.dt, "plant"), cfg.steps, "plant")


def _eigenvalues(W: np.ndarray) -> np.ndarray:
    """Eigenvalues of a symmetric W relative to its largest entry (no overflow near 1e308)."""
    scale = float(np.abs(W).max())
    return np.linalg.eigvalsh(W / scale) if scale > 0 else np.zeros(len(W))


def _positive_definite(weight: float | list[list[float]]) -> bool:
    if isinstance(weight, float | int):
        return weight > 0
    return bool(_eigenvalues(np.asarray(weight, dtype=float)).min() > 1e-12)


def _check_weight(weight: float | list[list[float]], sizes: tuple[int, ...], field: str) -> None:
    if isinstance(weight, float | int):
        if weight < 0:
            raise ValueError(f"{field}: must be >= 0, got {weight}")
        return
    try:
        rows, cols = _shape(weight)
    except ValueError as exc:
        raise ValueError(f"{field}: {exc}") from None
    if rows != cols or rows not in sizes:
        want = " or ".join(f"{s}x{s}" for s in sizes)
        raise ValueError(f"{field}: must be a scalar or {want}, got {rows}x{cols}")
    W = np.asarray(weight, dtype=float)
    if not np.allclose(W, W.T, atol=1e-12):
        raise ValueError(f"{field}: must be symmetric")
    if _eigenvalues(W).min() < -1e-10:
        raise ValueError(f"{field}: must be positive semidefinite")


def weight_matrix(weight: float | list[list[float]], block: int, repeat: int = 1) -> np.ndarray:
    """A weight as a matrix: ``s`` -> ``s I``; a ``block x block`` matrix repeated
    ``repeat`` times on the diagonal; a full lifted matrix as given."""
    size = block * repeat
    if isinstance(weight, float | int):
        return float(weight) * np.eye(size)
    W = np.asarray(weight, dtype=float)
    if W.shape[0] == size:
        return W
    return np.kron(np.eye(repeat), W)
