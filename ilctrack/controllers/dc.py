"""``dc``: direct collocation alone, run once open loop on the plant (paper eq. 25, Fig. 3).

    u = argmin sum_k u_k^T u_k  through the waypoints, on the nominal model

See :func:`ilctrack.core.collocation.direct_collocation` (a QP on an LTI model; on a
nonlinear ``kind: ode`` model the NLP of :mod:`ilctrack.core.collocation_nlp`, the RK4
step as the transition). Its planned path on the nominal model is kept as the artifact
``planned_y``.
"""

from __future__ import annotations

from typing import ClassVar, Literal

from ilctrack.config.schema import ScoredConfig
from ilctrack.controllers.base import LawDoc, LawSpec, StaticController
from ilctrack.core.collocation import direct_collocation
from ilctrack.core.problem import TrackingProblem


class DCConfig(ScoredConfig):
    """Direct collocation alone, run once open loop on the plant (paper eq. 25)."""

    kind: Literal["dc"] = "dc"
    # a nonlinear nominal model has the collocation NLP (ilctrack.core.collocation_nlp)
    nonlinear_nominal: ClassVar[bool] = True

    def collocation_use(self) -> str:
        return "the dc controller"


Config = DCConfig  # the name every law module gives its config model


class Collocation(StaticController):
    def __init__(self, problem: TrackingProblem) -> None:
        assert problem.collocation is not None
        u, x = direct_collocation(problem, problem.collocation)
        if problem.linearised:  # a kind: ode model: y = h(x)
            self.planned_outputs = problem.nominal.outputs(x[1:])
        else:
            self.planned_outputs = x[1:] @ problem.nominal.C.T
        super().__init__(u, max_trials=1)


def build(params: Config, problem: TrackingProblem) -> Collocation:
    return Collocation(problem)


SPEC = LawSpec(
    kind="dc",
    doc=LawDoc(
        label="DC",
        summary="direct collocation through waypoints, run once (paper eq. 25)",
        equation="u = argmin sum_k |u_k|^2  s.t. nominal dynamics, input limits, waypoints",
        model_required="nominal model, once (a nonlinear one: an IPOPT NLP)",
        plant_access="one open-loop trial",
    ),
    config=Config,
    build=build,
    artifacts=lambda controller: {"planned_y": controller.planned_outputs},
)
