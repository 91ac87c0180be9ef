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
# The four controllers of the paper's comparison (Table 1 and Fig. 4-7).
COMPARED = ("mpc", "ilc_qp", "ilc_lqr", "ilc_mf")


def paper_config(kind: str) -> dict[str, Any]:
    """The paper's experiment for one controller, as a new config mapping (safe to change)."""
    controller = {**CONTROLLERS[kind], "tolerance": 0.01, "norm": "inf"}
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
            "controller": controller,
        }
    )
