"""The paper's setup (sections 2-3) as configs, one per controller.

``configs/<kind>.yaml`` hold the same experiments; a test keeps them equal.
"""

from __future__ import annotations

import copy
from typing import Any

# paper eq. 7-9: the nominal double integrator
NOMINAL = {
    "A": [[0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 0]],
    "B": [[0, 0], [1, 0], [0, 0], [0, 1]],
    "C": [[1, 0, 0, 0], [0, 0, 1, 0]],
}
# paper eq. 10: the actual plant moves at 0.8 of the nominal velocity
ACTUAL = {**NOMINAL, "A": [[0, 0.8, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0.8], [0, 0, 0, 0]]}

CONTROLLERS: dict[str, dict[str, Any]] = {
    "mpc": {"kind": "mpc", "horizon": 20, "iterations": 10, "Q": 10.0, "R": 0.1},
    "dc": {"kind": "dc"},
    "ilc_qp": {"kind": "ilc_qp", "init": "dc", "max_iterations": 50},
    "ilc_lqr": {"kind": "ilc_lqr", "init": "dc", "max_iterations": 50, "Q": 10.0, "R": 0.1},
    "ilc_mf": {"kind": "ilc_mf", "init": "dc", "max_iterations": 200},
}
# paper eq. 25: the waypoints of direct collocation (outputs, at N/4, N/2, 3N/4). The text
# prints the third as (1, -1) once; eq. 25 and the circle say (-1, -1).
COLLOCATION = {
    "waypoints": [
        {"fraction": 0.25, "position": [-1.0, 1.0]},
        {"fraction": 0.5, "position": [-2.0, 0.0]},
        {"fraction": 0.75, "position": [-1.0, -1.0]},
    ]
}
# The outputs are the position in the plane (eq. 6, 9); the inputs accelerations (eq. 8).
SIGNALS = {
    "outputs": [{"name": "x", "unit": "m"}, {"name": "y", "unit": "m"}],
    "inputs": [{"name": "a_x", "unit": "m/s^2"}, {"name": "a_y", "unit": "m/s^2"}],
    "planar": True,
}
# The four controllers of the paper's comparison (Table 1 and Fig. 4-7).
COMPARED = ("mpc", "ilc_qp", "ilc_lqr", "ilc_mf")


# ILC-MF's count is chaotic in rounding (its Barzilai-Borwein step amplifies it about
# tenfold an update, docs/paper-notes.md): its Table 1 row (184 updates, 369 trials) was
# made from cvxpy/Clarabel's collocation input, which the direct solve (the default) meets
# to 3.6e-15; from the direct plan it is 128 updates, 257 trials (measured, issue 21). Its
# experiment keeps the solver its published count was made with.
COLLOCATION_SOLVER = {"ilc_mf": "clarabel"}


def paper_config(kind: str) -> dict[str, Any]:
    """The paper's experiment for one controller, as a new config mapping (safe to change)."""
    controller = {**CONTROLLERS[kind], "tolerance": 0.01, "norm": "inf"}
    collocation = dict(COLLOCATION)
    if kind in COLLOCATION_SOLVER:
        collocation["solver"] = COLLOCATION_SOLVER[kind]
    return copy.deepcopy(
        {
            "name": kind,
            "dt": 0.1,
            "duration": 10.0,
            "plant": ACTUAL,
            "nominal": NOMINAL,
            "x0": [0, 0, 0, 0],
            "reference": {"kind": "paper_circle"},
            "input_limits": [-5.0, 5.0],
            "collocation": collocation,
            "signals": SIGNALS,
            "controller": controller,
        }
    )


# The keys that make an experiment the paper's (what is controlled and how it is judged);
# the controller's own parameters and the names of the signals may differ.
SETUP_KEYS = (
    "dt",
    "duration",
    "plant",
    "nominal",
    "x0",
    "reference",
    "input_limits",
    "disturbance",
)


def is_paper_setup(cfg) -> bool:
    """True when a validated config is one of the paper's controllers (``CONTROLLERS``) on
    the paper's experiment: the same plant, model, initial state, reference, time grid,
    input limits and no disturbance. Only then do the paper's Table 1 columns describe it."""
    from ilctrack.config.experiment import ExperimentConfig

    kind = cfg.controller.kind
    if kind not in CONTROLLERS:
        return False
    # the schema only (defaults filled in, as in cfg); no numerical checks are needed
    paper = ExperimentConfig.model_validate(paper_config(kind)).model_dump(mode="json")
    mine = cfg.model_dump(mode="json")
    return all(mine[key] == paper[key] for key in SETUP_KEYS)
