"""``ilc_fir``: ILC with a general non-causal FIR learning filter L and the Q-filter, the
classic "heuristic" design (Bristow, Tharayil and Alleyne 2006, "A survey of iterative
learning control")::

    u_{k+1} = Q(u_k + L e_k),   (L e)[t] = sum_{j=0}^{n-1} taps[j] e[t + lead - j]

with e[s] = 0 outside the trial (s < 0 or s >= N), ``e_k[t]`` the error at time (t+1) dt,
the first sample ``u[t]`` moves (:mod:`ilctrack.core.signals`). ``taps`` are scalars (times
I, for ninputs = noutputs) or ninputs x noutputs matrices; ``lead`` shifts the window ahead
(``lead = 0``: causal, the taps act on e[t], e[t-1], ...). Q is the ``q_filter`` every
learning law shares (a zero-phase Butterworth, :mod:`ilctrack.core.filters`), and
``learning_gain`` scales L. No model is used: L is designed by hand, typically from the
frequency criterion |Q(e^{jw}) (1 - e^{jw lead} L(e^{jw}) P(e^{jw}))| < 1, which
``check-contraction`` states for this law beside the finite-trial operator
(:mod:`ilctrack.criterion.frequency`). P/PD-type ILC (``ilc_pd``) is the two-tap case
``taps = [kp + kd, -kd]``.

Lifted, du = L e with L block banded Toeplitz: ``taps[j]`` on block diagonal ``lead - j``.
"""

from __future__ import annotations

from typing import ClassVar, Literal

import numpy as np
from pydantic import Field

from ilctrack.config.schema import Integer, LearningConfig, ScalarOrMatrix
from ilctrack.controllers.base import IterationOperator, LawDoc, LawSpec, LearningLaw
from ilctrack.controllers.ilc_pd import check_gain, gain_matrix, shifted
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.protocol import State, Trial, Update


class ILCFIRConfig(LearningConfig):
    """FIR-filter ILC: u_{k+1} = Q(u_k + L e_k), (L e)[t] = sum_j taps[j] e[t + lead - j]."""

    kind: Literal["ilc_fir"] = "ilc_fir"
    nonlinear_nominal: ClassVar[bool] = True  # see ScoredConfig
    taps: list[ScalarOrMatrix] = Field(
        min_length=1,
        description="The learning filter's taps, lag 0 first: each a scalar (times I) or "
        "ninputs x noutputs; du[t] = sum_j taps[j] e[t + lead - j].",
    )
    lead: Integer = Field(
        0,
        description="Samples the filter's window is shifted ahead (non-causal for lead > 0); "
        "errors outside the trial count as 0.",
    )


Config = ILCFIRConfig  # the name every law module gives its config model


def tap_matrices(params: Config, problem: TrackingProblem) -> np.ndarray:
    """The taps as ``(ntaps, ninputs, noutputs)``."""
    m, p = problem.nominal.ninputs, problem.nominal.noutputs
    return np.stack([gain_matrix(tap, m, p) for tap in params.taps])


class FIRLaw(LearningLaw):
    def __init__(
        self,
        problem: TrackingProblem,
        *,
        taps: np.ndarray,
        lead: int,
        init: str,
        max_iterations: int,
    ) -> None:
        self.problem = problem
        self.taps, self.lead = taps, lead
        self.init = init
        self.max_trials = max_iterations + 1

    def update(self, state: State, trial: Trial, measured) -> Update:
        du = np.zeros_like(trial.u)
        for j, tap in enumerate(self.taps):
            du += shifted(trial.e, self.lead - j) @ tap.T  # taps[j] e[t + lead - j]
        return Update(trial.u + du, state)


def check(params: Config, problem: TrackingProblem) -> None:
    m, p, N = problem.nominal.ninputs, problem.nominal.noutputs, problem.N
    for j, tap in enumerate(params.taps):
        check_gain(tap, f"controller.taps.{j}", m, p, "tap means that multiple of I")
    if abs(params.lead) >= N:
        raise ValueError(
            f"controller.lead: |{params.lead}| samples is not less than the trial's N = {N}"
        )


def build(params: Config, problem: TrackingProblem) -> FIRLaw:
    return FIRLaw(
        problem,
        taps=tap_matrices(params, problem),
        lead=params.lead,
        init=params.init,
        max_iterations=params.max_iterations,
    )


def learning_matrix(params: Config, problem: TrackingProblem) -> np.ndarray:
    """The lifted L: ``taps[j]`` on block diagonal ``lead - j`` (above the main one when
    positive)."""
    N = problem.N
    taps = tap_matrices(params, problem)
    return sum(np.kron(np.eye(N, k=params.lead - j), tap) for j, tap in enumerate(taps))


def learning_filter(params: Config, problem: TrackingProblem) -> tuple[np.ndarray, int]:
    return tap_matrices(params, problem), params.lead


SPEC = LawSpec(
    kind="ilc_fir",
    doc=LawDoc(
        label="ILC-FIR",
        summary="a hand-designed non-causal FIR learning filter and the Q-filter, model-free",
        equation="u_{k+1} = Q(u_k + L e_k),  (L e)[t] = sum_j taps[j] e_k[t + lead - j]",
        model_required="none (the filter designed by hand, e.g. from a frequency response)",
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
