"""check-contraction on the simulated operators (long trials) against the dense criterion
where both fit, and at a size the dense path cannot take."""

import numpy as np
import pytest

from ilctrack.core.operators import SimulatedLifted
from ilctrack.criterion.contraction import check_contraction
from ilctrack.criterion.norms import operator_criterion
from tests.conftest import make_config, random_plant, velocity_gain_plant


def figures(report):
    f = report.paper
    return {
        "norm_2": f.figures.norm_2,
        "norm_inf": f.figures.norm_inf,
        "rho": f.figures.spectral_radius,
    }


@pytest.mark.parametrize(
    "top",
    [
        {},  # the paper's plant: M = 0.2 I up to the rounding of the data
        {"plant": velocity_gain_plant(0.6)},
    ],
)
def test_operator_figures_equal_the_dense_ones(top):
    common = ("dt=0.05", "controller.init=zeros")
    dense = figures(check_contraction(make_config("ilc_qp", *common, **top)))
    operator = figures(
        check_contraction(make_config("ilc_qp", *common, "nominal.representation=operator", **top))
    )
    for name in ("norm_2", "norm_inf", "rho"):
        a, b = dense[name], operator[name]
        assert a.status == b.status == "ok", (name, a, b)
        # each within its own stated accuracy of the other's value
        assert abs(a.value - b.value) <= (a.accuracy + b.accuracy) * max(a.value, 1.0)


def test_operator_norms_equal_the_dense_matrix_on_a_random_plant():
    from ilctrack.core.models import StateSpace

    def model(seed):
        data = random_plant(np.random.default_rng(seed), 3, 2, 2)
        return StateSpace(*(np.asarray(data[k], dtype=float) for k in "ABC")).discretize(0.1)

    nominal, actual = model(1), model(1)
    actual = type(actual)(A=actual.A * 0.97, B=actual.B * 1.05, C=actual.C, dt=actual.dt)
    N = 150
    figs = operator_criterion(SimulatedLifted(actual, N), SimulatedLifted(nominal, N))
    Ga, Gn = actual.lifted(N), nominal.lifted(N)
    M = np.eye(2 * N) - np.linalg.solve(Gn.T, Ga.T).T
    if figs.norm_2.status == "ok":
        assert figs.norm_2.value == pytest.approx(np.linalg.norm(M, 2), rel=1e-6)
    assert figs.norm_inf.status == "ok"
    assert figs.norm_inf.value == pytest.approx(np.abs(M).sum(axis=1).max(), rel=1e-6)


def test_contraction_of_a_long_trial_is_stated():
    """N = 5000 (10,000 rows: the dense path refused it): figures or honest statuses."""
    report = check_contraction(make_config("ilc_qp", "dt=0.002", "controller.init=zeros"))
    out = report.to_dict()
    assert out["spectral_radius"] == pytest.approx(0.2)
    assert out["method"].startswith("operator path")
    for key in ("norm_2", "norm_inf"):
        assert (out[key] is None) == (out[f"{key}_status"] != "ok")
