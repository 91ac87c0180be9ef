"""``ilc_pd``: P/PD-type (Arimoto) ILC, model-free::

    u_{k+1}[t] = u_k[t] + kp e_k[t] + kd (e_k[t] - e_k[t-1]),   e_k[-1] = 0

where ``e_k[t]`` is the error at time (t+1) dt, the first sample that ``u[t]`` moves (the
package's signal convention, :mod:`ilctrack.core.signals`). ``kp`` and ``kd`` are scalars (times
I, for ninputs = noutputs) or ninputs x noutputs matrices; ``kd: 0`` (the default) is
P-type ILC. Lifted, du = L e with L block lower bidiagonal: ``kp + kd`` on the diagonal
and ``-kd`` below it. Its iteration operator I - G_actual L is what ``check-contraction``
reports for this law; its spectral radius is that of I - (C B_d)(kp + kd).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from ilctrack.core.protocol import State, Trial, Update

from ilctrack.controllers.base import LawDoc, LawSpec, LearningLaw
from ilctrack.core.problem import TrackingProblem
from ilctrack.config.schema import LearningConfig, ScalarOrMatrix
from ilctrack.core.numerics import shape


class ILCPDConfig(LearningConfig):
    """P/PD-type ILC: u_{k+1}[t] = u_k[t] + kp e_k[t] + kd (e_k[t] - e_k[t-1])."""

    kind: Literal["ilc_pd"] = "ilc_pd"
    kp: ScalarOrMatrix = Field(
        description="Proportional learning gain: a scalar (times I) or ninputs x noutputs."
    )
    kd: ScalarOrMatrix = Field(
        0.0, description="Derivative learning gain: a scalar (times I) or ninputs x noutputs."
    )


Config = ILCPDConfig  # the name every law module gives its config model


def gain_matrix(gain: float | list[list[float]], ninputs: int, noutputs: int) -> np.ndarray:
    """A gain as an ninputs x noutputs matrix (a scalar s is s I)."""
    if isinstance(gain, float | int):
        return float(gain) * np.eye(ninputs, noutputs)
    return np.asarray(gain, dtype=float)


class PDLaw(LearningLaw):
    def __init__(
        self,
        problem: TrackingProblem,
        *,
        kp: np.ndarray,
        kd: np.ndarray,
        init: str,
        max_iterations: int,
    ) -> None:
        self.problem = problem
        self.kp, self.kd = kp, kd
        self.init = init
        self.max_trials = max_iterations + 1

    def update(self, state: State, trial: Trial, measured) -> Update:
        e = trial.e
        e_before = np.vstack([np.zeros((1, e.shape[1])), e[:-1]])  # e_k[t-1], e_k[-1] = 0
        du = e @ self.kp.T + (e - e_before) @ self.kd.T
        return Update(trial.u + du, state)


def check(params: Config, problem: TrackingProblem) -> None:
    m, p = problem.nominal.ninputs, problem.nominal.noutputs
    for name in ("kp", "kd"):
        gain = getattr(params, name)
        if isinstance(gain, float | int):
            if m != p and gain != 0:
                raise ValueError(
                    f"controller.{name}: a scalar gain means {name} I, which needs ninputs = "
                    f"noutputs; give an ninputs x noutputs = {m}x{p} matrix"
                )
            continue
        try:
            rows, cols = shape(gain)
        except ValueError as exc:
            raise ValueError(f"controller.{name}: {exc}") from None
        if (rows, cols) != (m, p):
            raise ValueError(
                f"controller.{name}: must be a scalar or ninputs x noutputs = {m}x{p}, "
                f"got {rows}x{cols}"
            )


def build(params: Config, problem: TrackingProblem) -> PDLaw:
    m, p = problem.nominal.ninputs, problem.nominal.noutputs
    return PDLaw(
        problem,
        kp=gain_matrix(params.kp, m, p),
        kd=gain_matrix(params.kd, m, p),
        init=params.init,
        max_iterations=params.max_iterations,
    )


def learning_matrix(params: Config, problem: TrackingProblem) -> np.ndarray:
    """The lifted L of du = L e: kp + kd on the block diagonal, -kd below it."""
    m, p, N = problem.nominal.ninputs, problem.nominal.noutputs, problem.N
    kp, kd = gain_matrix(params.kp, m, p), gain_matrix(params.kd, m, p)
    return np.kron(np.eye(N), kp + kd) - np.kron(np.eye(N, k=-1), kd)


SPEC = LawSpec(
    kind="ilc_pd",
    doc=LawDoc(
        label="ILC-PD",
        summary="P/PD-type (Arimoto) ILC on the measured error, model-free",
        equation="u_{k+1}[t] = u_k[t] + kp e_k[t] + kd (e_k[t] - e_k[t-1]),  e_k[-1] = 0",
        model_required="none (gains tuned by hand)",
        plant_access="one open-loop trial per update",
    ),
    config=Config,
    build=build,
    check=check,
    learning_matrix=learning_matrix,
)
