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

Steps (``step``):

* ``bb`` (the default, the paper's): eq. 43 as above, ``initial_step`` on the first update.
* ``fixed``: alpha_k = ``initial_step`` at every update.
* ``bb_safeguarded``: the BB step, checked before it is run. After the adjoint trial(s),
  one more trial (request ``gradient_direction``) measures g_k = G h_k, so the next error
  is known for any step, e_{k+1}(alpha) = e_k - alpha g_k (linear plant). The first step
  (and the step whenever BB's curvature test fails) is the exact line-search (Cauchy)
  step alpha_c = ||h_k||^2 / ||g_k||^2, which lowers ||e||_2 and scales with the plant
  (||g_k|| / ||h_k|| estimates ||G||): no fixed first step to tune. A BB step longer
  than alpha_c is halved, down to alpha_c, until ||e_{k+1}(alpha)||_2 is at most the
  largest of the last ``memory`` errors and at most ||e_0||_2 (a non-monotone line
  search: Grippo, Lampariello and Lucidi 1986; Raydan 1997), preferring a step that keeps
  the configured norm of e_{k+1} within the same bounds. So ||e_k||_2 never exceeds
  ||e_0||_2 (for a linear, noise-free plant); three plant trials per update (trial,
  adjoint, direction) instead of two. The configured norm may still rise above its
  first value: on the paper's setup G^T e_0 raises max |e| for every step size (the
  gradient of ||e||_2^2 is not a descent direction of max |e| there). ``curvature:
  direction_trial`` takes the BB step from the last update's measured G h instead of
  from differences of successive trials: alpha = ||h_{k-1}||^2 / ||G h_{k-1}||^2, the
  lagged Cauchy step (BB1; Raydan and Svaiter 2002). It is the same step on a
  noise-free plant up to the BB1/BB2 choice, but no difference of two noisy trials
  enters it: under measurement noise the differences' curvature is mostly the noise's.

Noise and disturbances (the law does not know of them; it is built to survive them):

* ``free_response``: ``auto`` measures the free response once, by a ``zero_input`` trial,
  when x0 != 0 (exact for a deterministic plant); ``every_update`` measures it afresh at
  every update, so a repeating disturbance and the current initial state are subtracted
  from the trials they affect; ``differential`` runs every experiment v as u_k + v and
  subtracts the measured y_k of the trial just run: G v = y(u_k + v) - y_k cancels the
  free response and every repeating disturbance with no zero-input trial at all.
* ``repeats``: every experiment (adjoint, direction, free response) is run this many times
  and its outputs averaged: the measurement noise in G v falls as 1 / sqrt(repeats).
* ``experiment_scale``: each experiment input v is scaled to max |v| = experiment_scale
  and its response scaled back (linearity), so the signal-to-noise ratio of the adjoint
  trial does not fall as the error it is made of shrinks.

Diagnostics per update: ``step_size`` alpha_k; with ``bb_safeguarded`` also
``cauchy_step`` alpha_c and ``gain_estimate`` ||g_k|| / ||h_k|| (a lower estimate of ||G||).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import ClassVar, Literal

import numpy as np
from pydantic import Field

from ilctrack.config.schema import Integer, LearningConfig, Number
from ilctrack.controllers.base import IterationOperator, LawDoc, LawSpec
from ilctrack.core.collocation import initial_input
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.protocol import Request, State, Trial, Update
from ilctrack.core.signals import error_norm, time_reverse


class ILCMFConfig(LearningConfig):
    """Model-free ILC: adjoint by a time-reversed trial, Barzilai-Borwein step (eq. 37-43)."""

    kind: Literal["ilc_mf"] = "ilc_mf"
    nonlinear_nominal: ClassVar[bool] = True  # see ScoredConfig
    max_iterations: Integer = Field(
        200, ge=0, le=10_000, description="Most learning updates (at most 10,000)."
    )
    initial_step: Number = Field(
        0.01, gt=0, description="alpha on the first update and when BB fails (eq. 43)."
    )
    step_difference: Literal["input", "error"] = Field(
        "input",
        description="BB difference of eq. 42: input (u_k - u_{k-1}, correct) "
        "or error (e_k - e_{k-1}, as printed; diverges on the paper's setup).",
    )
    step: Literal["bb", "bb_safeguarded", "fixed"] = Field(
        "bb",
        description="bb: eq. 43 (paper); bb_safeguarded: BB checked against a measured "
        "G h before it is run (non-monotone line search, first step scaled to the plant); "
        "fixed: initial_step at every update.",
    )
    memory: Integer = Field(
        20, ge=1, description="bb_safeguarded: errors the non-monotone line search looks back on."
    )
    curvature: Literal["differences", "direction_trial"] = Field(
        "differences",
        description="bb_safeguarded's BB step: differences (eq. 41-43, of successive "
        "trials) or direction_trial (the last update's ||h||^2 / ||G h||^2, measured "
        "by its direction trial: BB1, robust to noise).",
    )
    free_response: Literal["auto", "every_update", "differential"] = Field(
        "auto",
        description="auto: a zero-input trial once when x0 != 0; every_update: one at every "
        "update; differential: experiments run around u_k, y_k subtracted (no zero-input "
        "trial).",
    )
    repeats: Integer = Field(
        1, ge=1, le=100, description="Runs of every experiment, averaged against noise."
    )
    experiment_scale: Number | None = Field(
        None,
        gt=0,
        description="Scale every experiment input to this max |v| (response scaled back); "
        "default: unscaled.",
    )
    adjoint: Literal["reversed_trial", "per_channel"] = Field(
        "reversed_trial",
        description="reversed_trial: tau G tau e from one trial (eq. 39; equals G^T e when "
        "every Markov parameter is symmetric); per_channel: G^T e for any plant, from "
        "ninputs * noutputs trials.",
    )


Config = ILCMFConfig  # the name every law module gives its config model


class ModelFreeLaw:
    """State: ``free`` (the measured free response, or None), the previous iterate
    ``u_prev``, ``e_prev``, ``h_prev`` (None before the first update) and, for
    ``bb_safeguarded``, the error norms so far (``norms_2``, ``norms``)."""

    def __init__(self, problem: TrackingProblem, params: Config) -> None:
        self.problem = problem
        self.init = params.init
        self.max_trials = params.max_iterations + 1
        self.initial_step = params.initial_step
        self.step_difference = params.step_difference
        self.adjoint = params.adjoint
        self.step = params.step
        self.memory = params.memory
        self.curvature = params.curvature
        self.norm = params.norm
        self.free_response = params.free_response
        self.repeats = params.repeats
        self.scale = params.experiment_scale
        self._measure_free = problem.has_free_response or params.free_response == "every_update"

    def start(self):
        state = {"free": None, "u_prev": None, "e_prev": None, "h_prev": None}
        if self.step == "bb_safeguarded":
            state |= {"norms_2": np.zeros(0), "norms": np.zeros(0), "cauchy_prev": None}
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

    # -- experiments: what is run for an input v, and how G v is read back ------------
    def _gain(self, v: np.ndarray) -> float:
        """The factor c an experiment input is run at (c v), undone on its response."""
        size = float(np.abs(v).max()) if v.size else 0.0
        return self.scale / size if self.scale is not None and size > 0 else 1.0

    def _needs_free(self, state: State) -> bool:
        if self.free_response == "differential":
            return False
        return self._measure_free and (
            self.free_response == "every_update" or state["free"] is None
        )

    def _experiments(self, kind: str, inputs: list[np.ndarray], trial: Trial) -> list[Request]:
        """Each experiment input v, run ``repeats`` times: keys ``<kind>.<i>.<repeat>``."""
        out = []
        for i, v in enumerate(inputs):
            u = self._gain(v) * v
            if self.free_response == "differential":
                u = trial.u + u
            out += [Request(kind, u, key=f"{kind}.{i}.{r}") for r in range(self.repeats)]
        return out

    def _responses(
        self, kind: str, inputs, measured: Mapping[str, np.ndarray], baseline
    ) -> list[np.ndarray]:
        """G v for each experiment input v of ``kind``, from its (repeated) measured outputs."""
        out = []
        for i, v in enumerate(inputs):
            runs = [measured[f"{kind}.{i}.{r}"] for r in range(self.repeats)]
            y = np.mean(runs, axis=0) if self.repeats > 1 else runs[0]
            if baseline is not None:
                y = y - baseline  # G u, less the free response d (or less y_k)
            out.append(y / self._gain(v))
        return out

    def requests(self, state: State, trial: Trial, measured) -> tuple[Request, ...]:
        """First the free response (when needed) and the adjoint experiments; then, for
        ``bb_safeguarded``, the trial along the direction h they measured (G h)."""
        if not measured:
            out = []
            if self._needs_free(state):
                zero = np.zeros_like(trial.u)
                out += [
                    Request("zero_input", zero, key=f"zero_input.0.{r}")
                    for r in range(self.repeats)
                ]
            out += self._experiments("time_reversed_error", self._adjoint_inputs(trial.e), trial)
            return tuple(out)
        if self.step == "bb_safeguarded" and "gradient_direction.0.0" not in measured:
            h = self._measured_adjoint(state, trial, measured)[0]
            return tuple(self._experiments("gradient_direction", [h], trial))
        return ()

    def _measured_adjoint(self, state: State, trial: Trial, measured):
        """(h, the free response, the baseline responses are taken against)."""
        free = state["free"]
        if self._needs_free(state):
            free = self._responses("zero_input", [np.zeros(0)], measured, None)[0]
        baseline = trial.y if self.free_response == "differential" else free
        inputs = self._adjoint_inputs(trial.e)
        responses = self._responses("time_reversed_error", inputs, measured, baseline)
        return self._adjoint(trial.e, responses), free, baseline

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

    def _bb_step(self, state: State, u, e, h) -> float | None:
        """alpha of eq. 43, or None when the curvature condition fails (or no history)."""
        if state["u_prev"] is None:
            return None
        dh = (h - state["h_prev"]).reshape(-1)
        diff = u - state["u_prev"] if self.step_difference == "input" else e - state["e_prev"]
        curvature = float(dh @ diff.reshape(-1))
        return -curvature / float(dh @ dh) if curvature < 0 else None

    def _safeguarded(self, state: State, e, h, g, bb: float | None):
        """The step of the non-monotone line search on the predicted e - alpha g, and its
        diagnostics."""
        hh, gg = float(np.sum(h * h)), float(np.sum(g * g))
        cauchy = hh / gg if gg > 0 else 0.0
        norms_2 = np.append(state["norms_2"], np.linalg.norm(e))
        norms = np.append(state["norms"], error_norm(e, self.norm))
        bound_2 = min(norms_2[0], norms_2[-self.memory :].max())
        bound = min(norms[0], norms[-self.memory :].max())
        if self.curvature == "direction_trial":
            # BB1 along the last direction, from its measured G h: the lagged Cauchy step
            # (Raydan and Svaiter 2002), with no difference of two noisy trials in it
            prev = state["cauchy_prev"]
            bb = None if prev is None else float(prev)
        # a BB step below alpha_c also lowers ||e||_2 (any step in (0, 2 alpha_c) does)
        candidates = [cauchy if bb is None else bb]
        while candidates[-1] > cauchy:
            candidates.append(max(0.5 * candidates[-1], cauchy))
        fits_2 = [a for a in candidates if np.linalg.norm(e - a * g) <= bound_2] or [cauchy]
        fits = [a for a in fits_2 if error_norm(e - a * g, self.norm) <= bound]
        alpha = (fits or fits_2)[0]
        diagnostics = {
            "cauchy_step": cauchy,
            "gain_estimate": float(np.sqrt(gg / hh)) if hh else 0.0,
        }
        return alpha, {"norms_2": norms_2, "norms": norms, "cauchy_prev": cauchy}, diagnostics

    def update(self, state: State, trial: Trial, measured: tuple[np.ndarray, ...]) -> Update:
        h, free, baseline = self._measured_adjoint(state, trial, measured)
        u, e = trial.u, trial.e
        bb = self._bb_step(state, u, e, h)
        extra, diagnostics = {}, {}
        if self.step == "fixed":
            alpha = self.initial_step
        elif self.step == "bb":
            alpha = self.initial_step if bb is None else bb
        else:
            (g,) = self._responses("gradient_direction", [h], measured, baseline)
            alpha, extra, diagnostics = self._safeguarded(state, e, h, g, bb)
        new_state = {"free": free, "u_prev": u, "e_prev": e, "h_prev": h, **extra}
        return Update(u + alpha * h, new_state, {"step_size": alpha, **diagnostics})


def check(params: Config, problem: TrackingProblem) -> None:
    m, p = problem.nominal.ninputs, problem.nominal.noutputs
    if m != p:
        raise ValueError(
            f"controller.kind: ilc_mf runs the plant on its own error, so it needs "
            f"ninputs = noutputs, got {m} inputs and {p} outputs"
        )


def build(params: Config, problem: TrackingProblem) -> ModelFreeLaw:
    return ModelFreeLaw(problem, params)


SPEC = LawSpec(
    kind="ilc_mf",
    doc=LawDoc(
        label="ILC-MF",
        summary="gradient ILC, adjoint measured by a time-reversed trial, Barzilai-Borwein step",
        equation="u_{k+1} = u_k + alpha_k tau G tau e_k,  alpha_k by Barzilai-Borwein (eq. 43)",
        model_required="none (plant as a black box)",
        plant_access="trials only: per update one extra time-reversed trial (adjoint: "
        "reversed_trial, exact G^T e only for SISO or decoupled square plants, whose lifted G "
        "is symmetric up to time reversal) or ninputs*noutputs (adjoint: per_channel, needed "
        "by any other square plant); step: bb_safeguarded adds one trial per update; "
        "a zero-input trial when x0 != 0 (free_response: auto), at every update "
        "(every_update) or none (differential); every experiment times `repeats`",
    ),
    config=Config,
    build=build,
    check=check,
    operator=IterationOperator(
        none_because="its step alpha_k (Barzilai-Borwein) is computed from the errors "
        "themselves, so du is not a fixed linear map L e_k and I - G_actual L does not exist",
    ),
)
