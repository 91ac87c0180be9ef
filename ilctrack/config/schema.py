"""Building blocks of the config schema, shared by ``config.py`` and the laws' own config
models (each law module owns the model of its ``controller:`` section).

Schema only: types, bounds and descriptions. Numerical checks on the built problem live
with the laws (``check``) and in :mod:`ilctrack.experiment.build`.
"""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Discriminator, Field, Tag

from ilctrack.core.signals import NormKind

# Strict: YAML's `true` is not the number 1, and `2.5` or "10" is not an integer.
Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Integer = Annotated[int, Field(strict=True)]
Matrix = list[list[Number]]
# A per-channel level (a weight, a standard deviation): one number for every channel, or
# one per channel.
Levels = Number | list[Number]


def _weight_form(value: object) -> str:
    return "matrix" if isinstance(value, list) else "number"


# A scalar s meaning s * I, or a full matrix. The form is chosen by the value's type, so a
# bad value gets the one error of the form it tried. A weight (``Weight``) is also checked
# symmetric and PSD where it is used (ilctrack.core.numerics.check_weight); a gain is not.
ScalarOrMatrix = Annotated[
    Annotated[Number, Tag("number")] | Annotated[Matrix, Tag("matrix")],
    Discriminator(_weight_form),
]
Weight = ScalarOrMatrix

SolverName = Literal["clarabel", "osqp", "scs"]


def _norm_as_text(value: object) -> object:
    # YAML reads `norm: 2` as an integer; the norm is a name.
    return str(value) if isinstance(value, int) and not isinstance(value, bool) else value


NormName = Annotated[NormKind, BeforeValidator(_norm_as_text)]


class Schema(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ScoredConfig(Schema):
    """What every controller shares: when a trial counts as on target."""

    # whether the law runs on a nonlinear nominal model (kind: ode): on its linearisation
    # along the predicted trajectory (model-based laws), or on its dimensions alone
    # (model-free laws); a law declares it in its own config model
    nonlinear_nominal: ClassVar[bool] = False

    tolerance: Number = Field(0.01, gt=0, description="Converged when norm(e) < tolerance.")
    norm: NormName = Field(
        "inf", description="Error norm: inf (max |e| over samples and axes), 2 or rms."
    )

    def describe(self) -> str | None:
        """The label of this configured instance where its kind alone does not say
        enough ("MPC (output feedback)"); None: the law's label."""
        return None

    def measures_state(self) -> bool:
        """Whether its plans are policies that measure the plant's full state (full-state
        MPC): the plant must then have the nominal model's states."""
        return False

    def collocation_use(self) -> str | None:
        """What needs direct collocation (the config's ``collocation:`` section) in this
        law, said for a person ("ilc_qp with init: dc"); None when nothing does."""
        return None


class QFilterConfig(Schema):
    """A zero-phase Butterworth low-pass on every learned input (ilctrack.core.filters)."""

    cutoff_hz: Number = Field(gt=0, description="Design cutoff in Hz (gain 1/2 there, zero phase).")
    order: Integer = Field(2, ge=1, le=10, description="Butterworth order.")
    padding: Literal["even", "odd", "constant"] = Field(
        "even",
        description="How the ends of the trial are extended before filtering: even "
        "(mirrored), odd (mirrored through the end value) or constant.",
    )


class LearningConfig(ScoredConfig):
    """What every learning law shares: its first input and when to stop."""

    init: Literal["dc", "zeros"] = Field(
        "dc", description="Input of trial 0: dc (direct collocation, needs `collocation`) or zeros."
    )
    # A run keeps every trial's error norm and diagnostics (metrics.json; measured: 17 KB
    # for 300 ILC-MF trials), so 10,000 updates stay far within the 32 MB `run --check`
    # reads back; an unbounded count (2**63 passed validation) runs without end.
    max_iterations: Integer = Field(
        50,
        ge=0,
        le=10_000,
        description="Most learning updates (trials after the first; at most 10,000).",
    )
    divergence_factor: Number = Field(
        1e6, gt=1, description="Diverged when norm(e) > this times the first trial's norm(e)."
    )
    growth_window: Integer = Field(
        10,  # ilctrack.experiment.stopping: measured against P/PD-type ILC's transients
        ge=0,
        description="Diverged when norm(e) rose at each of this many consecutive trials and "
        "stands above the first trial's (sustained growth, seen early); 0: never.",
    )
    q_filter: QFilterConfig | None = Field(
        None, description="Q-filter: u_{k+1} = Q(u_k + learning_gain du); default none."
    )
    learning_gain: Number = Field(
        1.0, gt=0, le=1, description="gamma in u_{k+1} = Q(u_k + gamma du); default 1."
    )

    def collocation_use(self) -> str | None:
        return f"{self.kind} with init: dc" if self.init == "dc" else None
