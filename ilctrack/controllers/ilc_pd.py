"""``ilc_pd``: P/PD-type (Arimoto) ILC, model-free, with a lead of ``lead`` samples::

    u_{k+1}[t] = u_k[t] + kp e_k[t + lead] + kd (e_k[t + lead] - e_k[t + lead - 1])

with e_k[s] = 0 outside the trial (s < 0 or s >= N), where ``e_k[t]`` is the error at time
(t+1) dt, the first sample that ``u[t]`` moves (the package's signal convention,
:mod:`ilctrack.core.signals`). ``kp`` and ``kd`` are scalars (times I, for ninputs =
noutputs) or ninputs x noutputs matrices; ``kd: 0`` (the default) is P-type ILC. ``lead``
(default 0) shifts the error the law learns from ahead in time: the standard fix for a
plant whose response to an input appears late (a relative degree above 1, a delay, a slow
first Markov parameter C B_d), whose error at t+1 says little about u[t] (the linear
phase lead of Longman 2000, "Iterative learning control and repetitive control for
engineering practice"; Bristow, Tharayil and Alleyne 2006, "A survey of iterative learning
control"). The last ``lead`` inputs learn
from errors past the trial's end, taken as 0.

Lifted, du = L e. With ``lead: 0`` L is block lower bidiagonal (``kp + kd`` on the
diagonal, ``-kd`` below it), so the iteration operator I - G_actual L that
``check-contraction`` reports is block lower-triangular Toeplitz and its spectral radius
is exactly that of I - (C B_d)(kp + kd). With a lead, L is the same bands moved ``lead``
blocks above the diagonal (non-causal). As a filter L is time-invariant (the taps
``kp + kd`` and ``-kd`` at lags 0 and 1, shifted by the lead), so check-contraction also
states the frequency-domain criterion (:mod:`ilctrack.criterion.frequency`).
"""

from __future__ import annotations

from typing import ClassVar, Literal

import numpy as np
from pydantic import Field

from ilctrack.config.schema import Integer, LearningConfig, ScalarOrMatrix
from ilctrack.controllers.base import IterationOperator, LawDoc, LawSpec, LearningLaw
from ilctrack.core.numerics import shape
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.protocol import State, Trial, Update


class ILCPDConfig(LearningConfig):
    """P/PD-type ILC: u_{k+1}[t] = u_k[t] + kp e_k[t+lead] + kd (e_k[t+lead] - e_k[t+lead-1])."""

    kind: Literal["ilc_pd"] = "ilc_pd"
    nonlinear_nominal: ClassVar[bool] = True  # see ScoredConfig
    kp: ScalarOrMatrix = Field(
        description="Proportional learning gain: a scalar (times I) or ninputs x noutputs."
    )
    kd: ScalarOrMatrix = Field(
        0.0, description="Derivative learning gain: a scalar (times I) or ninputs x noutputs."
    )
    lead: Integer = Field(
        0,
        ge=0,
        description="Samples the learned error is shifted ahead: u[t] learns from "
        "e[t + lead] (0: Arimoto's law as printed); errors past the trial's end count as 0.",
    )


Config = ILCPDConfig  # the name every law module gives its config model


def gain_matrix(gain: float | list[list[float]], ninputs: int, noutputs: int) -> np.ndarray:
    """A gain as an ninputs x noutputs matrix (a scalar s is s I)."""
    if isinstance(gain, float | int):
        return float(gain) * np.eye(ninputs, noutputs)
    return np.asarray(gain, dtype=float)


def shifted(e: np.ndarray, lead: int) -> np.ndarray:
    """``out[t] = e[t + lead]`` for ``e`` ``(N, channels)``, 0 where t + lead is outside
    [0, N); ``lead`` may be negative (a delay)."""
    N = e.shape[0]
    out = np.zeros_like(e)
    if abs(lead) >= N:
        return out
    if lead >= 0:
        out[: N - lead] = e[lead:]
    else:
        out[-lead:] = e[: N + lead]
    return out


class PDLaw(LearningLaw):
    def __init__(
        self,
        problem: TrackingProblem,
        *,
        kp: np.ndarray,
        kd: np.ndarray,
        init: str,
        max_iterations: int,
        lead: int = 0,
    ) -> None:
        self.problem = problem
        self.kp, self.kd = kp, kd
        self.lead = lead
        self.init = init
        self.max_trials = max_iterations + 1

    def update(self, state: State, trial: Trial, measured) -> Update:
        e = shifted(trial.e, self.lead)  # e_k[t + lead], 0 past the end
        e_before = shifted(trial.e, self.lead - 1)  # e_k[t + lead - 1], 0 outside the trial
        du = e @ self.kp.T + (e - e_before) @ self.kd.T
        return Update(trial.u + du, state)


def check(params: Config, problem: TrackingProblem) -> None:
    m, p = problem.nominal.ninputs, problem.nominal.noutputs
    if params.lead >= problem.N:
        raise ValueError(
            f"controller.lead: {params.lead} samples is not less than the trial's N = "
            f"{problem.N}: every input would learn from errors past the end"
        )
    for name in ("kp", "kd"):
        check_gain(getattr(params, name), f"controller.{name}", m, p, f"gain means {name} I")


def check_gain(
    gain, field: str, m: int, p: int, scalar: str = "gain means that multiple of I"
) -> None:
    """ValueError naming ``field`` unless ``gain`` is a scalar (that multiple of I, which
    needs m = p unless it is 0) or an ``m x p`` (ninputs x noutputs) matrix; shared by the
    laws whose learning filter is made of such gains (ILC-PD, ILC-FIR)."""
    if isinstance(gain, float | int):
        if m != p and gain != 0:
            raise ValueError(
                f"{field}: a scalar {scalar}, which needs ninputs = "
                f"noutputs; give an ninputs x noutputs = {m}x{p} matrix"
            )
        return
    try:
        rows, cols = shape(gain)
    except ValueError as exc:
        raise ValueError(f"{field}: {exc}") from None
    if (rows, cols) != (m, p):
        raise ValueError(
            f"{field}: must be a scalar or ninputs x noutputs = {m}x{p}, got {rows}x{cols}"
        )


def build(params: Config, problem: TrackingProblem) -> PDLaw:
    m, p = problem.nominal.ninputs, problem.nominal.noutputs
    return PDLaw(
        problem,
        kp=gain_matrix(params.kp, m, p),
        kd=gain_matrix(params.kd, m, p),
        init=params.init,
        max_iterations=params.max_iterations,
        lead=params.lead,
    )


def learning_matrix(params: Config, problem: TrackingProblem) -> np.ndarray:
    """The lifted L of du = L e: kp + kd on block diagonal ``lead`` (above the main one),
    -kd on the block diagonal below that."""
    m, p, N = problem.nominal.ninputs, problem.nominal.noutputs, problem.N
    kp, kd = gain_matrix(params.kp, m, p), gain_matrix(params.kd, m, p)
    lead = params.lead
    return np.kron(np.eye(N, k=lead), kp + kd) - np.kron(np.eye(N, k=lead - 1), kd)


def learning_filter(params: Config, problem: TrackingProblem) -> tuple[np.ndarray, int]:
    """L as a time-invariant filter: taps ``(2, ninputs, noutputs)`` at lags 0 and 1
    (``kp + kd``, ``-kd``: du[t] = sum_j taps[j] e[t + lead - j]) and the lead."""
    m, p = problem.nominal.ninputs, problem.nominal.noutputs
    kp, kd = gain_matrix(params.kp, m, p), gain_matrix(params.kd, m, p)
    return np.stack([kp + kd, -kd]), params.lead


SPEC = LawSpec(
    kind="ilc_pd",
    doc=LawDoc(
        label="ILC-PD",
        summary="P/PD-type (Arimoto) ILC on the measured error, model-free",
        equation="u_{k+1}[t] = u_k[t] + kp e_k[t+lead] + kd (e_k[t+lead] - e_k[t+lead-1]),  "
        "e_k = 0 outside the trial",
        model_required="none (gains tuned by hand)",
        plant_access="one open-loop trial per update",
    ),
    config=Config,
    build=build,
    check=check,
    operator=IterationOperator(
        learning_matrix=learning_matrix,
        learning_filter=learning_filter,
    ),
)
