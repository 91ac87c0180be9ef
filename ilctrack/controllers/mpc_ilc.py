"""``mpc_ilc``: MPC with a feedforward learned from trial to trial. Feedback handles what
changes from trial to trial, learning what repeats.

Every trial runs the configured MPC (``mpc:``: ``mpc`` with or without an observer, or
``mpc_offset_free``) in closed loop, with a feedforward ``f`` added to its input (the sum
clipped to ``input_limits``)::

    u_k = clip(MPC(k, measurement_k) + f_k)

The feedforward is learned by a learning law chosen in the config (``learning:``: any
registered open-loop learning law), exactly as that law learns an input, but
on the closed-loop system: without active limits, the MPC is a linear controller, so the
output is ``y = T f + y_0`` with ``T`` the lifted map of the closed loop from ``f`` to
``y`` (:func:`ilctrack.core.closed_loop.closed_loop`) and ``y_0`` the trial of plain MPC. The
law is given ``T`` of the NOMINAL model under the MPC as its model (a model-free law is
given nothing and measures ``T`` on the plant: its experiments are closed-loop trials with
the MPC in the loop), so its update ``f_{k+1} = f_k + L e_k`` contracts when
``||I - T_actual L|| < 1``; ``ilctrack check-contraction`` states the figures for the
closed loops (``T_actual``: the same MPC on the actual plant). Trial 0 is plain MPC
(``f = 0``). Every trial, the law's extra experiments included, is a plant trial.

Where the limits are active the map is no longer linear and ``T`` is its unconstrained
model; the clip keeps every input applied within the limits. ``q_filter`` and
``learning_gain`` act on the feedforward. The feedforward of the last trial is the run's
artifact ``feedforward`` (``trials.npz``), ready to be applied.

On a nonlinear nominal model (``kind: ode``) the closed loop under the
successive-linearisation MPC is itself nonlinear: the law learns on its linearisations
(:class:`ilctrack.core.nonlinear_mpc.ClosedLoopModel`, through ``G_at``), as any law on any
nonlinear model (:func:`check_nonlinear` says what is refused there).

The default learning law is norm-optimal ILC, not ILC-QP: ILC-QP applies ``T^{-1}``, and
``T`` of the paper's closed loop has condition number 5e3, so under measurement noise its
feedforward is mostly amplified noise (2 mm of noise gives inputs of 29 m/s^2 and, clipped
to the limits, a diverging run), while norm-optimal's ``R`` bounds the gain of every
direction (the same convergence on the noise-free paper setup: below 1e-3 in 3 updates).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Literal, Union

import numpy as np
from pydantic import Field, SerializationInfo, field_serializer, model_validator

from ilctrack.config.schema import LearningConfig
from ilctrack.controllers import ilc_norm_optimal, mpc, mpc_offset_free
from ilctrack.controllers.base import LawDoc, LawSpec
from ilctrack.controllers.mpc import MPCLoop
from ilctrack.core.closed_loop import closed_loop
from ilctrack.core.filters import robust
from ilctrack.core.models import DiscreteStateSpace
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.protocol import Request, State, Trial, Update

FEEDBACK = (mpc, mpc_offset_free)
# Every registered open-loop learning law, by kind: the registry binds them
# (:func:`bind_learning_laws`) once every law module is imported, so a law added later
# learns inside mpc_ilc with no edit here.
LEARNER_SPECS: dict[str, LawSpec] = {}
FEEDBACK_MODULES = {module.SPEC.kind: module for module in FEEDBACK}
# what the run loop reads: set on the mpc_ilc controller, not in `mpc:` or `learning:`
LOOP_FIELDS = tuple(LearningConfig.model_fields)
MPC_LOOP_FIELDS = ("iterations", "tolerance", "norm")

InnerMPC = Annotated[
    Union[tuple(module.Config for module in FEEDBACK)],  # noqa: UP007 - built at run time
    Field(discriminator="kind"),
]


class MPCILCConfig(LearningConfig):
    """MPC with a feedforward learned trial to trial on the closed loop."""

    # on a nonlinear nominal model: the closed loop's linearisations (check_nonlinear)
    nonlinear_nominal: ClassVar[bool] = True
    kind: Literal["mpc_ilc"] = "mpc_ilc"
    init: Literal["zeros"] = Field(
        "zeros", description="Trial 0 is plain MPC: a zero feedforward (the only choice)."
    )
    mpc: InnerMPC = Field(
        default_factory=mpc.MPCConfig,
        description="The feedback: an mpc or mpc_offset_free section (kind, horizon, Q, R, "
        "observer, ...); its iterations, tolerance and norm are this controller's.",
    )
    # Learner: the union of the registered learning laws' configs, resolved when the
    # registry binds them (bind_learning_laws), once every law module is imported
    learning: Learner = Field(  # noqa: F821
        default_factory=ilc_norm_optimal.ILCNormOptimalConfig,
        description="The learning law for the feedforward (default ilc_norm_optimal): its "
        "own parameters (kind, solver, Q, R, step, ...); max_iterations, tolerance and the "
        "other loop settings are this controller's.",
    )

    @model_validator(mode="after")
    def _loop_settings_here(self) -> MPCILCConfig:
        for name in MPC_LOOP_FIELDS:
            if name in self.mpc.model_fields_set:
                raise ValueError(
                    f"mpc.{name}: the trials are mpc_ilc's; set controller."
                    f"{'max_iterations' if name == 'iterations' else name} instead"
                )
        for name in LOOP_FIELDS:
            if name in self.learning.model_fields_set:
                raise ValueError(
                    f"learning.{name}: mpc_ilc runs the trials; set controller.{name} instead"
                )
        return self

    # A dump (the resolved config.yaml of a run) holds the sections without the settings
    # that are this controller's, so that it validates again as it was given.
    @field_serializer("mpc")
    def _mpc_own(self, section, info: SerializationInfo):
        return section.model_dump(mode=info.mode, exclude=set(MPC_LOOP_FIELDS))

    @field_serializer("learning")
    def _learning_own(self, section, info: SerializationInfo):
        return section.model_dump(mode=info.mode, exclude=set(LOOP_FIELDS))

    def describe(self) -> str:
        mpc_label = FEEDBACK_MODULES[self.mpc.kind].SPEC.label_for(self.mpc)
        return f"{mpc_label} + {LEARNER_SPECS[self.learning.kind].label}"

    def measures_state(self) -> bool:
        return self.mpc.measures_state()


Config = MPCILCConfig  # the name every law module gives its config model


def bind_learning_laws(specs: list[LawSpec]) -> None:
    """Let ``learning:`` be any of ``specs`` (the registry's open-loop learning laws)."""
    LEARNER_SPECS.clear()
    LEARNER_SPECS.update({spec.kind: spec for spec in specs})
    section = Annotated[
        Union[tuple(spec.config for spec in specs)],  # noqa: UP007 - built at run time
        Field(discriminator="kind"),
    ]
    MPCILCConfig.model_rebuild(force=True, _types_namespace={"Learner": section})


def learner_params(params: Config) -> Any:
    """The learning law's config with the loop settings of ``params`` (and init zeros)."""
    return params.learning.model_copy(
        update={name: getattr(params, name) for name in LOOP_FIELDS} | {"init": "zeros"}
    )


def feedback(params: Config, problem: TrackingProblem) -> MPCLoop:
    return FEEDBACK_MODULES[params.mpc.kind].mpc_loop(params.mpc, problem)


def learned_problem(problem: TrackingProblem, loop: MPCLoop) -> TrackingProblem:
    """What the learning law sees: the nominal closed loop under the MPC as its model
    (input: the feedforward), the same reference, driven by it even at f = 0. On a
    nonlinear nominal model that closed loop is nonlinear
    (:class:`ilctrack.core.nonlinear_mpc.ClosedLoopModel`, from the model's x0), and the law
    learns on its linearisations (``G_at``) as on any nonlinear model."""
    if problem.linearised:
        from ilctrack.core.nonlinear_mpc import ClosedLoopModel

        return TrackingProblem(
            nominal=ClosedLoopModel(problem.nominal, loop.state_policy, problem.input_limits),
            reference=problem.reference,
            x0=problem.x0,
            input_limits=None,
            representation=problem.representation,
            driven=True,
        )
    model = closed_loop(problem.nominal, loop.linear)
    return TrackingProblem(
        nominal=model,
        reference=problem.reference,
        x0=np.zeros(model.nstates),
        input_limits=None,
        representation=problem.representation,
        driven=True,
    )


def _prefixed(error: ValueError, section: str) -> ValueError:
    text = str(error)
    if text.startswith("controller."):
        text = f"controller.{section}.{text.removeprefix('controller.')}"
    return ValueError(text)


def check(params: Config, problem: TrackingProblem) -> None:
    if getattr(params.mpc, "backend", None) == "nlp":
        raise ValueError(
            "controller.mpc.backend: mpc_ilc learns on the closed loop of the MPC as a linear "
            "controller, and the nlp backend is not one: use condensed (or cvxpy)"
        )
    if problem.linearised:
        check_nonlinear(params)
    try:
        FEEDBACK_MODULES[params.mpc.kind].check(params.mpc, problem)
        loop = feedback(params, problem)
    except ValueError as exc:
        raise _prefixed(exc, "mpc") from None
    inner = learned_problem(problem, loop)
    # (a nonlinear closed loop has no spectral radius; its run reports divergence)
    radius = 0.0 if problem.linearised else float(np.abs(np.linalg.eigvals(inner.nominal.A)).max())
    if not radius < 1:
        raise ValueError(
            f"controller.mpc: the MPC does not stabilise the nominal model (closed-loop "
            f"spectral radius {radius:.6g}); learning needs a stable loop: change its "
            "horizon or weights"
        )
    try:
        LEARNER_SPECS[params.learning.kind].check(learner_params(params), inner)
    except ValueError as exc:
        raise _prefixed(exc, "learning") from None


def check_nonlinear(params: Config) -> None:
    """ValueError unless mpc_ilc can run on a nonlinear nominal model with ``params``: the
    state-feedback successive-linearisation ``mpc`` and a learning law that learns on
    linearisations (its config's ``nonlinear_nominal``)."""
    inner = params.mpc
    if inner.kind != "mpc":
        raise ValueError(
            f"controller.mpc.kind: on a nonlinear nominal model mpc_ilc runs the mpc law "
            f"(successive linearisation), not {inner.kind}"
        )
    if inner.observer is not None:
        raise ValueError(
            "controller.mpc.observer: mpc_ilc on a nonlinear nominal model learns on the "
            "state-feedback closed loop; output feedback (the extended Kalman filter) is not "
            "modelled in it: remove the observer"
        )
    if not params.learning.nonlinear_nominal:
        able = [k for k, s in LEARNER_SPECS.items() if s.config.nonlinear_nominal]
        raise ValueError(
            f"controller.learning.kind: {LEARNER_SPECS[params.learning.kind].label} needs a "
            "linear model of the closed loop, and on a nonlinear nominal model it is "
            f"nonlinear; learn with {', '.join(able)}"
        )


class MPCILC:
    """The controller: every plan is the MPC's policy with the learning law's current
    feedforward; the law's state and plans are kept as they are, under ``learning.``."""

    def __init__(self, loop: MPCLoop, law, max_trials: int) -> None:
        self.loop, self.law, self.max_trials = loop, law, max_trials
        self.feedforward: np.ndarray | None = None  # the last plan's (artifact feedforward)

    @staticmethod
    def _inner(state: State) -> State:
        return {k.removeprefix("learning."): v for k, v in state.items() if k != "feedforward"}

    def _state(self, feedforward: np.ndarray, inner: State) -> State:
        return {"feedforward": feedforward} | {f"learning.{k}": v for k, v in inner.items()}

    def _trial(self, state: State, trial: Trial) -> Trial:
        return Trial(u=state["feedforward"], y=trial.y, e=trial.e)

    def _requests(self, requests) -> tuple[Request, ...]:
        return tuple(Request(r.kind, self.loop.policy(r.u), key=r.key) for r in requests)

    def start(self):
        f, inner = self.law.start()
        self.feedforward = f
        return self.loop.policy(f), self._state(f, inner)

    def requests(self, state: State, trial: Trial, measured) -> tuple[Request, ...]:
        inner = self.law.requests(self._inner(state), self._trial(state, trial), measured)
        return self._requests(inner)

    def update(self, state: State, trial: Trial, measured) -> Update:
        update = self.law.update(self._inner(state), self._trial(state, trial), measured)
        f = self.feedforward = update.plan
        diagnostics = {**update.diagnostics, "max_abs_feedforward": float(np.abs(f).max())}
        return Update(self.loop.policy(f), self._state(f, update.state), diagnostics)


def build(params: Config, problem: TrackingProblem) -> MPCILC:
    loop = feedback(params, problem)
    inner = learned_problem(problem, loop)
    inner_params = learner_params(params)
    law = LEARNER_SPECS[params.learning.kind].build(inner_params, inner)
    law = robust(law, inner_params, problem.dt)  # q_filter, learning_gain: on f
    return MPCILC(loop, law, max_trials=params.max_iterations + 1)


@dataclass(frozen=True)
class LearnedSystem:
    """What a law learns on when it is not the plant itself: the actual and the nominal
    system (as the problem the learning law sees), and that law's spec and params."""

    actual: DiscreteStateSpace
    problem: TrackingProblem
    spec: LawSpec
    params: Any


def learns_on(params: Config, problem: TrackingProblem, plant: DiscreteStateSpace):
    """The closed loops under the MPC: on the actual plant and on the nominal model."""
    loop = feedback(params, problem)
    try:
        actual = closed_loop(plant, loop.linear)
    except ValueError as exc:
        raise ValueError(f"controller.mpc: {exc}") from None
    spec = LEARNER_SPECS[params.learning.kind]
    return LearnedSystem(actual, learned_problem(problem, loop), spec, learner_params(params))


SPEC = LawSpec(
    kind="mpc_ilc",
    doc=LawDoc(
        label="MPC + ILC",
        summary="MPC in closed loop with a feedforward learned on the closed loop by the "
        "configured learning law (learning: any registered learning law)",
        equation="u_k = clip(MPC(k, measurement) + f_k),  f_{j+1} = f_j + L_T e_j on T, the "
        "closed loop from f to y",
        model_required="nominal model (the MPC's, and the learning law's model of the closed loop)",
        plant_access="closed-loop trials: one per update, plus the learning law's experiments "
        "(each a closed-loop trial)",
    ),
    config=Config,
    build=build,
    check=check,
    closed_loop=True,
    learns_on=learns_on,
    artifacts=lambda controller: (
        {} if controller.feedforward is None else {"feedforward": controller.feedforward}
    ),
)
