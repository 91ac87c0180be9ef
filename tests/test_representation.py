"""nominal.representation: auto (ilctrack.core.operators.prefers_dense): the measured rule
per use of G, that the paper's configs keep the dense G for every use, and that a law past
its crossover, now on the simulated G, gives the update of the dense G."""

import numpy as np
import pytest
from conftest import make_config, random_plant

from ilctrack.controllers import REGISTRY
from ilctrack.core.operators import (
    AUTO_DENSE_ROWS,
    MAX_LIFTED,
    DenseLifted,
    SimulatedLifted,
    prefers_dense,
)
from ilctrack.core.protocol import Trial
from ilctrack.experiment.build import build_experiment


@pytest.mark.parametrize("use", ["solve", "normal", "adjoint", "default"])
def test_auto_is_dense_up_to_the_measured_rows_of_each_use(use):
    rows = AUTO_DENSE_ROWS[use]
    assert prefers_dense("auto", rows // 2, 2, 2, use)
    assert not prefers_dense("auto", rows // 2 + 1, 2, 2, use)
    assert prefers_dense("auto", rows, 1, 1, use)
    assert not prefers_dense("auto", rows + 1, 1, 1, use)
    # asked for, it is what was asked (lifted beyond the dense size is refused by build)
    assert prefers_dense("lifted", rows + 1, 1, 1, use)
    assert not prefers_dense("operator", 10, 1, 1, use)


def test_a_non_square_solve_stays_dense_while_it_fits():
    # the inverse system needs ninputs = noutputs; a wide G keeps its QR while it fits
    assert prefers_dense("auto", 1000, 3, 2, "solve")
    assert not prefers_dense("auto", 1000, 3, 2, "normal")
    assert not prefers_dense("auto", MAX_LIFTED, 3, 2, "solve")  # 12,000 rows: does not fit


@pytest.mark.parametrize(
    "kind, use",
    [("ilc_qp", "solve"), ("ilc_norm_optimal", "normal"), ("ilc_gradient", "adjoint")],
)
def test_the_paper_configs_keep_the_dense_G_for_every_use(kind, use):
    cfg = make_config("ilc_qp", controller={"kind": kind, "init": "dc"})
    problem = build_experiment(cfg).problem
    assert problem.N == 100 and problem.dense_for(use)
    law = REGISTRY[kind].build(cfg.controller, problem)
    assert law.G is problem.G and isinstance(law.G, DenseLifted)


def _update(kind: str, representation: str, plant: dict, N: int, params: dict, seed: int):
    """One update of ``kind`` on ``plant`` (nominal = plant) at N samples from a seeded
    random trial, G held as ``representation``; returns (law, plan)."""
    cfg = make_config(
        "ilc_qp",
        f"dt={10.0 / N}",
        plant=plant,
        nominal={**plant, "representation": representation},
        x0=[0.0] * len(plant["A"]),
        controller={"kind": kind, "init": "zeros", **params},
    )
    problem = build_experiment(cfg).problem
    law = REGISTRY[kind].build(cfg.controller, problem)
    rng = np.random.default_rng(seed)
    m, p = problem.nominal.ninputs, problem.nominal.noutputs
    u = rng.normal(size=(N, m))
    y = rng.normal(size=(N, p))
    plan = law.update(law.start()[1], Trial(u=u, y=y, e=problem.reference - y), ()).plan
    return law, plan


@pytest.mark.parametrize(
    "kind, params, N",
    [
        ("ilc_qp", {}, 260),  # 520 rows > 400
        ("ilc_norm_optimal", {"Q": 1.0, "R": 1e-3}, 320),  # 640 rows > 600
        ("ilc_gradient", {}, 520),  # 1040 rows > 1000
    ],
)
def test_past_its_crossover_auto_simulates_and_gives_the_dense_update(kind, params, N):
    # a plant not in the repo; for ILC-QP one whose inverse is stable (the paper's double
    # integrator at another velocity gain: zeros inside the unit circle)
    rng = np.random.default_rng(7)
    if kind == "ilc_qp":
        plant = {
            "A": [[0, 0.65, 0, 0], [0, -0.3, 0, 0], [0, 0, 0, 1.3], [0, 0, 0, -0.1]],
            "B": [[0, 0], [1, 0.2], [0, 0], [0.1, 1]],
            "C": [[1, 0, 0, 0], [0, 0, 1, 0]],
        }
    else:
        plant = random_plant(rng, 3, 2, 2)
    auto, plan_auto = _update(kind, "auto", plant, N, params, seed=3)
    dense, plan_dense = _update(kind, "lifted", plant, N, params, seed=3)
    assert isinstance(auto.G, SimulatedLifted) and isinstance(dense.G, DenseLifted)
    scale = np.abs(plan_dense).max()
    assert np.abs(plan_auto - plan_dense).max() < 1e-8 * scale


def test_ilc_qp_keeps_the_dense_G_when_the_inverse_system_blows_up():
    # the paper's plant with a third state per axis (a triple integrator): the sampled zero
    # at -3.73 makes the inverse system grow like 3.73^N, past 1e8 for N = 250
    A = np.zeros((6, 6))
    A[0, 1] = A[1, 2] = A[3, 4] = A[4, 5] = 1.0
    B = np.zeros((6, 2))
    B[2, 0] = B[5, 1] = 1.0
    C = np.zeros((2, 6))
    C[0, 0] = C[1, 3] = 1.0
    plant = {"A": A.tolist(), "B": B.tolist(), "C": C.tolist()}
    cfg = make_config(
        "ilc_qp",
        "dt=0.04",  # N = 250, 500 rows: auto would simulate
        plant=plant,
        nominal=plant,
        x0=[0.0] * 6,
        controller={"kind": "ilc_qp", "init": "zeros"},
    )
    problem = build_experiment(cfg).problem
    assert not problem.dense_for("solve")
    law = REGISTRY["ilc_qp"].build(cfg.controller, problem)
    assert isinstance(law.G, DenseLifted)
