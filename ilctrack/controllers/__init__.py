"""The controllers, one module each, and the registry that lists them.

Each module defines its config model (``Config``, one member of the ``controller.kind``
union), its check on the built problem, its controller and its ``SPEC``
(:class:`~ilctrack.controllers.base.LawSpec`). None of them sees the actual plant. A new
law is a new module and one line below.
"""

from __future__ import annotations

from ilctrack.controllers import dc, ilc_lqr, ilc_mf, ilc_qp, mpc
from ilctrack.controllers.base import LawSpec

REGISTRY: dict[str, LawSpec] = {
    spec.kind: spec
    for spec in (
        mpc.SPEC,
        dc.SPEC,
        ilc_qp.SPEC,
        ilc_lqr.SPEC,
        ilc_mf.SPEC,
    )
}


def spec(kind: str) -> LawSpec:
    return REGISTRY[kind]
