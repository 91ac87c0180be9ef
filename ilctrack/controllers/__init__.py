"""The controllers, one module each, and the registry that lists them.

Each module defines its config model (``Config``, one member of the ``controller.kind``
union), its check on the built problem, its controller and its ``SPEC``
(:class:`~ilctrack.controllers.base.LawSpec`). None of them sees the actual plant. A new
law is a new module and one line in ``MODULES``.
"""

from __future__ import annotations

from importlib import import_module

from ilctrack.controllers.base import LawSpec

# The registered controllers, in the order `ilctrack laws` and the schema list them.
MODULES = (
    "mpc",
    "dc",
    "ilc_qp",
    "ilc_lqr",
    "ilc_mf",
    "ilc_pd",
    "ilc_constrained",
    "ilc_norm_optimal",
    "ilc_gradient",
    "ilc_nlp",
    "ilc_fir",
    "mpc_offset_free",
    "mpc_ilc",
)

REGISTRY: dict[str, LawSpec] = {
    spec.kind: spec
    for spec in (import_module(f"ilctrack.controllers.{name}").SPEC for name in MODULES)
}

# mpc_ilc composes: it learns with any registered open-loop learning law.
import_module("ilctrack.controllers.mpc_ilc").bind_learning_laws(
    [spec for spec in REGISTRY.values() if spec.learning and not spec.closed_loop]
)
