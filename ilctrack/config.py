"""Experiment configs: YAML in, typed and validated objects out.

Everything a run needs is checked here, at the edge; code further in trusts these
objects. Errors name the dotted field (``plant.B``) and the shapes involved.
"""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationInfo,
    field_validator,
    model_validator,
)

Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Matrix = list[list[Number]]
# A weight: a scalar s meaning s * I, or a full (symmetric, PSD) matrix.
Weight = Number | Matrix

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
    max_iterations: int = Field(
        50, ge=0, description="Most learning updates (trials after the first)."
    )
    divergence_factor: Number = Field(
        1e6, gt=1, description="Diverged when norm(e) > this times the first trial's norm(e)."
    )


class MPCController(_Scored):
    """Receding-horizon MPC on the nominal model (paper eq. 19-24)."""

    kind: Literal["mpc"] = "mpc"
    horizon: int = Field(20, ge=1, description="Prediction horizon in steps.")
    iterations: int = Field(10, ge=1, description="How often the task is repeated.")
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
    max_iterations: int = Field(200, ge=0, description="Most learning updates.")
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

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$", description="Used in the result folder name.")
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
    seed: int = Field(0, description="Random seed (recorded; no randomness in the paper setup).")

    @field_validator("duration")
    @classmethod
    def _whole_steps(cls, duration: float, info: ValidationInfo) -> float:
        dt = info.data.get("dt")
        if dt is not None:
            steps = duration / dt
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
            raise ValueError(
                "must have the plant's dimensions (nstates, ninputs, noutputs) = "
                f"{plant.dims()}, got {nominal.dims()}"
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
        if isinstance(ctrl, ILCMFController) and m != p:
            raise ValueError(
                f"controller.kind: ilc_mf runs the plant on its own error, so it needs "
                f"ninputs = noutputs, got {m} inputs and {p} outputs"
            )
        if isinstance(ctrl, DCController) or getattr(ctrl, "init", None) == "dc":
            col = self.collocation
            for i, wp in enumerate(col.waypoints):
                if len(wp.position) != p:
                    raise ValueError(
                        f"collocation.waypoints.{i}.position: must have noutputs = {p} entries, "
                        f"got {len(wp.position)}"
                    )
            if col.terminal_state is not None and len(col.terminal_state) != n:
                raise ValueError(
                    f"collocation.terminal_state: must have nstates = {n} entries, "
                    f"got {len(col.terminal_state)}"
                )
        return self

    @property
    def steps(self) -> int:
        """N, the samples in one trial."""
        return int(round(self.duration / self.dt))

    def initial_state(self) -> np.ndarray:
        n = self.plant.nstates
        return np.zeros(n) if self.x0 is None else np.asarray(self.x0, dtype=float)


def _check_weight(weight: float | list[list[float]], sizes: tuple[int, ...], field: str) -> None:
    if isinstance(weight, float | int):
        if weight < 0:
            raise ValueError(f"{field}: must be >= 0, got {weight}")
        return
    rows, cols = _shape(weight)
    if rows != cols or rows not in sizes:
        want = " or ".join(f"{s}x{s}" for s in sizes)
        raise ValueError(f"{field}: must be a scalar or {want}, got {rows}x{cols}")
    W = np.asarray(weight, dtype=float)
    if not np.allclose(W, W.T, atol=1e-12):
        raise ValueError(f"{field}: must be symmetric")
    if np.linalg.eigvalsh(W).min() < -1e-10 * max(1.0, float(np.abs(W).max())):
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
