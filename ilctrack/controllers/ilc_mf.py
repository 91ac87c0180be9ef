"""``ilc_mf``: model-free ILC (paper section 3.4, eq. 37-43). Gradient ILC with the adjoint
measured on the plant and a Barzilai-Borwein step::

    h_k = G*(e_k) = tau G tau e_k                       (eq. 39)
    u_{k+1} = u_k + alpha_k h_k                         (eq. 40)
    dh = h_k - h_{k-1},  du = u_k - u_{k-1}             (eq. 41-42)
    alpha_k = -dh^T du / dh^T dh   if dh^T du < 0,  else initial_step   (eq. 43)

G is never read, and the law never runs the plant: it *requests* experiments, which the
trial loop runs through the trial source. ``tau G tau e`` is the time-reversed output of a
trial run on the time-reversed error (request ``time_reversed_error``), minus the free
response when x0 != 0 (measured once by a ``zero_input`` trial). That equals G^T e when
every Markov parameter C A^k B is symmetric (the paper's plant: SISO or decoupled square
MIMO). ``adjoint: per_channel`` gives G^T e for any square plant from ninputs * noutputs
trials, each exciting one input with one reversed error channel.

The paper prints du = e_k - e_{k-1} in eq. 42; ``step_difference: error`` is that literal
reading. With the input difference the step is the BB2 step of min ||e||^2 / 2.
Diagnostic per update: ``step_size`` alpha_k.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from ilctrack.controllers.base import LawSpec, Request, State, Trial, Update
from ilctrack.controllers.collocation import initial_input
from ilctrack.problem import TrackingProblem
from ilctrack.schema import Integer, LearningConfig, Number
from ilctrack.signals import time_reverse


class ILCMFConfig(LearningConfig):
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


Config = ILCMFConfig  # the name every law module gives its config model


class ModelFreeLaw:
    """State: ``free`` (the measured free response, or None), and the previous iterate
    ``u_prev``, ``e_prev``, ``h_prev`` (None before the first update)."""

    def __init__(
        self,
        problem: TrackingProblem,
        *,
        init: str,
        max_iterations: int,
        initial_step: float,
        step_difference: str,
        adjoint: str,
    ) -> None:
        self.problem = problem
        self.init = init
        self.max_trials = max_iterations + 1
        self.initial_step = initial_step
        self.step_difference = step_difference
        self.adjoint = adjoint
        self._measure_free = bool(np.any(problem.x0))

    def start(self):
        state = {"free": None, "u_prev": None, "e_prev": None, "h_prev": None}
        return initial_input(self.problem, self.init), state

    def _adjoint_inputs(self, e: np.ndarray) -> list[np.ndarray]:
        if self.adjoint == "reversed_trial":
            return [time_reverse(e)]
        channels = e.shape[1]
        inputs = []
        for out in range(channels):
            for inp in range(channels):
                u = np.zeros_like(e)
                u[:, inp] = time_reverse(e[:, out])
                inputs.append(u)
        return inputs

    def requests(self, state: State, trial: Trial) -> tuple[Request, ...]:
        out = []
        if self._measure_free and state["free"] is None:
            out.append(Request("zero_input", np.zeros_like(trial.u)))
        kind = "time_reversed_error"
        out += [Request(kind, u) for u in self._adjoint_inputs(trial.e)]
        return tuple(out)

    def _adjoint(self, e: np.ndarray, responses: list[np.ndarray]) -> np.ndarray:
        """G*(e) of eq. 39 from the measured responses G u of the adjoint requests."""
        if self.adjoint == "reversed_trial":
            return time_reverse(responses[0])
        channels = e.shape[1]
        h = np.zeros_like(e)
        for i, y in enumerate(responses):
            out, inp = divmod(i, channels)
            # (G^T e)_inp = sum_out G_{out,inp}^T e_out,  G_{out,inp}^T = tau G_{out,inp} tau
            h[:, inp] += time_reverse(y[:, out])
        return h

    def update(self, state: State, trial: Trial, measured: tuple[np.ndarray, ...]) -> Update:
        measured = list(measured)
        free = state["free"]
        if self._measure_free and free is None:
            free = measured.pop(0)
        if free is not None:
            measured = [y - free for y in measured]  # G u, less the free response d
        u, e = trial.u, trial.e
        h = self._adjoint(e, measured)
        alpha = self.initial_step
        if state["u_prev"] is not None:
            dh = (h - state["h_prev"]).reshape(-1)
            if self.step_difference == "input":
                diff = u - state["u_prev"]
            else:
                diff = e - state["e_prev"]
            curvature = float(dh @ diff.reshape(-1))
            if curvature < 0:
                alpha = -curvature / float(dh @ dh)
        new_state = {"free": free, "u_prev": u, "e_prev": e, "h_prev": h}
        return Update(u + alpha * h, new_state, {"step_size": alpha})


def check(params: Config, problem: TrackingProblem) -> None:
    m, p = problem.nominal.ninputs, problem.nominal.noutputs
    if m != p:
        raise ValueError(
            f"controller.kind: ilc_mf runs the plant on its own error, so it needs "
            f"ninputs = noutputs, got {m} inputs and {p} outputs"
        )


def build(params: Config, problem: TrackingProblem) -> ModelFreeLaw:
    return ModelFreeLaw(
        problem,
        init=params.init,
        max_iterations=params.max_iterations,
        initial_step=params.initial_step,
        step_difference=params.step_difference,
        adjoint=params.adjoint,
    )


SPEC = LawSpec(
    kind="ilc_mf",
    label="ILC-MF",
    summary="gradient ILC, adjoint measured by a time-reversed trial, Barzilai-Borwein step",
    equation="u_{k+1} = u_k + alpha_k tau G tau e_k,  alpha_k by Barzilai-Borwein (eq. 43)",
    model_required="none (plant as a black box)",
    plant_access="trials only: per update one extra time-reversed trial (reversed_trial; "
    "exact G^T e for SISO or decoupled square plants) or ninputs*noutputs (per_channel; "
    "any square plant), plus one zero-input trial when x0 != 0",
    config=Config,
    build=build,
    check=check,
)
