"""Figures of the criterion of paper eq. 46-47 against closed forms, dense computation,
exact rational arithmetic and the iteration they predict."""

import json
from dataclasses import asdict
from fractions import Fraction

import numpy as np
import pytest

from ilctrack.core.models import StateSpace
from ilctrack.criterion.norms import CriterionFigures, operator_figures, paper_criterion

FIGURES = ("norm_2", "norm_inf", "spectral_radius")


def per_axis(A: list, B: list, C: list, naxes: int = 2) -> StateSpace:
    """``naxes`` identical decoupled axes (block-diagonal A, B, C)."""
    eye = np.eye(naxes)
    return StateSpace(np.kron(eye, A), np.kron(eye, B), np.kron(eye, C))


def double_integrator(gain: float) -> StateSpace:
    """The paper's plant (eq. 7-10) with velocity gain ``gain``: transfer gain / s^2."""
    return per_axis([[0, gain], [0, 0]], [[0], [1]], [[1, 0]])


def triple_integrator(gain: float) -> StateSpace:
    """Position, velocity, acceleration per axis: transfer gain / s^3."""
    return per_axis([[0, gain, 0], [0, 0, 1], [0, 0, 0]], [[0], [0], [1]], [[1, 0, 0]])


def markov(plant: StateSpace, N: int, dt: float = 0.1) -> np.ndarray:
    return plant.discretize(dt).markov_parameters(N)


def dense_figures(plant: StateSpace, nominal: StateSpace, N: int, dt: float = 0.1):
    """The dense computation: M by np.linalg.solve, norms by np.linalg.norm, and the
    spectral radius from M's diagonal block (eigvals of the lifted M is O(1) wrong)."""
    G_a, G_n = plant.discretize(dt).lifted(N), nominal.discretize(dt).lifted(N)
    M = np.eye(G_a.shape[0]) - np.linalg.solve(G_n.T, G_a.T).T
    p = plant.C.shape[0]
    rho = np.abs(np.linalg.eigvals(M[:p, :p])).max()
    return M, {"norm_2": np.linalg.norm(M, 2), "norm_inf": np.linalg.norm(M, np.inf),
               "spectral_radius": rho}  # fmt: skip


def assert_serialisable(figures: CriterionFigures) -> None:
    """No NaN or Infinity anywhere, values present exactly when ok."""
    json.dumps(asdict(figures), allow_nan=False)
    for name in FIGURES:
        fig = getattr(figures, name)
        if fig.status == "ok":
            assert np.isfinite(fig.value) and 0 < fig.accuracy < 1
        else:
            assert fig.value is None and fig.accuracy is None
            assert fig.reason and "\n" not in fig.reason


def random_plant(rng: np.random.Generator, nstates: int, width: int) -> StateSpace:
    """A random stable continuous plant with C B of full rank (ninputs = noutputs)."""
    A = rng.normal(size=(nstates, nstates))
    A -= (np.max(np.linalg.eigvals(A).real) + 0.5) * np.eye(nstates)
    return StateSpace(A, rng.normal(size=(nstates, width)), rng.normal(size=(width, nstates)))


@pytest.mark.parametrize("gain", [0.3, 0.8, 1.5, 2.5])
def test_paper_plant_figures_are_the_mismatch_factor(gain):
    # G_actual = gain G_nominal, so M = (1 - gain) I: every figure is |1 - gain|.
    figures = paper_criterion(
        markov(double_integrator(gain), 100), markov(double_integrator(1), 100)
    )
    for name in FIGURES:
        fig = getattr(figures, name)
        assert fig.status == "ok", fig.reason
        assert fig.value == pytest.approx(abs(1 - gain), abs=1e-9)
        # the stated bound holds, and is not vacuous
        assert abs(fig.value - abs(1 - gain)) <= fig.accuracy * max(fig.value, 1)
        assert fig.accuracy <= 1e-5
    # cond_2(G_nominal) by dense SVD: sigma_min is ~1e-6 sigma_max, well above rounding
    s = np.linalg.svd(double_integrator(1).discretize(0.1).lifted(100), compute_uv=False)
    assert figures.condition_nominal == pytest.approx(s[0] / s[-1], rel=1e-6)
    assert_serialisable(figures)


def exact_inverse_markov(h: np.ndarray) -> list[Fraction]:
    """Markov parameters of T(h)^{-1} for a SISO float sequence, in exact arithmetic."""
    H = [Fraction(float(x)) for x in h]
    g = [1 / H[0]]
    for k in range(1, len(H)):
        g.append(-sum(H[j] * g[k - j] for j in range(1, k + 1)) / H[0])
    return g


def exact_operator_markov(h_a: np.ndarray, h_n: np.ndarray) -> list[Fraction]:
    """Markov parameters of I - T(h_a) T(h_n)^{-1} for SISO float data, exactly."""
    g = exact_inverse_markov(h_n[:, 0, 0])
    pairs = zip(h_n[:, 0, 0], h_a[:, 0, 0], strict=True)
    delta = [Fraction(float(n)) - Fraction(float(a)) for n, a in pairs]
    return [sum(delta[j] * g[k - j] for j in range(k + 1)) for k in range(len(delta))]


def test_triple_integrator_is_ill_conditioned_because_the_data_do_not_hold_0_2():
    h_a, h_n = markov(triple_integrator(0.8), 100), markov(triple_integrator(1), 100)
    figures = paper_criterion(h_a, h_n)
    assert_serialisable(figures)
    # The sampled model has a zero at -3.73, so G_nominal^{-1} grows like 3.73^k. The
    # exact operator of these float Markov parameters (rational arithmetic, one axis; the
    # axes are decoupled and identical) is nowhere near 0.2 I: rounding at 1e-16 in h_a,
    # amplified by 3.73^100, dominates. So no method may report 0.2 as the data's figure.
    m = exact_operator_markov(h_a, h_n)
    assert float(sum(abs(x) for x in m)) > 1e30  # the exact ||M||_inf of the data
    for name in ("norm_2", "norm_inf"):
        fig = getattr(figures, name)
        assert fig.status == "ill_conditioned"
        assert "cond(G_nominal)" in fig.reason
    # cond(G_nominal) = ||G|| ||T(g)|| with T(g) from the exact inverse: 5.5e62. (A dense
    # SVD reports ~5e21 or 5e22 because its sigma_min is rounding noise, eps ||G||.)
    g = exact_inverse_markov(h_n[:, 0, 0])
    lifted_g = np.tril(np.array([[float(g[i - j]) for j in range(100)] for i in range(100)]))
    G = triple_integrator(1).discretize(0.1).lifted(100)
    exact_condition = np.linalg.norm(G, 2) * np.linalg.norm(lifted_g, 2)
    assert 5e62 < exact_condition < 6e62
    assert exact_condition / 10 < figures.condition_nominal < exact_condition * 10
    # The diagonal block I - D_a D_n^{-1} is well conditioned: that figure is exact.
    assert figures.spectral_radius.status == "ok"
    assert figures.spectral_radius.value == pytest.approx(0.2, abs=1e-12)


def test_triple_integrator_long_horizon_reports_overflow_of_the_inverse():
    # 3.73^1000 is beyond the float range: no condition number, no norms, no exception.
    figures = paper_criterion(
        markov(triple_integrator(0.8), 1000), markov(triple_integrator(1), 1000)
    )
    assert_serialisable(figures)
    assert figures.condition_nominal is None
    assert figures.norm_2.status == figures.norm_inf.status == "ill_conditioned"


@pytest.mark.parametrize("width", [1, 2])
def test_random_well_conditioned_plants_match_the_dense_computation(width):
    N, matched = 30, 0
    for seed in range(1, 12):
        rng = np.random.default_rng(seed)
        plant = random_plant(rng, 3, width)
        nominal = StateSpace(plant.A * (1 + 0.1 * rng.normal(size=plant.A.shape)), plant.B, plant.C)
        h_a, h_n = markov(plant, N), markov(nominal, N)
        figures = paper_criterion(h_a, h_n)
        assert_serialisable(figures)
        if width == 1 and figures.norm_inf.status == "ok":
            # whatever the conditioning, an ok figure is within its stated accuracy of
            # the exact operator of these float data (rational arithmetic)
            exact = float(sum(abs(x) for x in exact_operator_markov(h_a, h_n)))
            fig = figures.norm_inf
            assert abs(fig.value - exact) <= fig.accuracy * max(fig.value, 1)
        dense_condition = np.linalg.cond(nominal.discretize(0.1).lifted(N))
        if dense_condition > 1e8:
            # seeds 3 and 6 (SISO), 7 and 9 (2x2) have zeros far outside the unit circle:
            # the dense figures are not accurate enough to compare with
            continue
        matched += 1
        _, dense = dense_figures(plant, nominal, N)
        for name in FIGURES:
            fig = getattr(figures, name)
            assert fig.status == "ok", fig.reason
            assert fig.value == pytest.approx(dense[name], rel=1e-9)
        # a power-iteration estimate: a lower one, and close
        assert 0.98 * dense_condition < figures.condition_nominal <= dense_condition * (1 + 1e-9)
    assert matched >= 9


def test_norm_2_bounds_the_iteration_and_is_attained():
    rng = np.random.default_rng(5)
    plant = random_plant(rng, 3, 2)
    nominal = StateSpace(plant.A * (1 + 0.2 * rng.normal(size=plant.A.shape)), plant.B, plant.C)
    N = 30
    norm_2 = paper_criterion(markov(plant, N), markov(nominal, N)).norm_2.value
    M, _ = dense_figures(plant, nominal, N)
    # paper eq. 46: e_{k+1} = M e_k falls by at most norm_2 at every trial
    e = rng.normal(size=M.shape[0])
    for _ in range(50):
        e_next = M @ e
        assert np.linalg.norm(e_next) <= norm_2 * np.linalg.norm(e) * (1 + 1e-9)
        e = e_next / np.linalg.norm(e_next)
    # over many errors the worst one-trial ratio stays below norm_2 and approaches it:
    # random errors, then the errors of a power iteration on M^T M (the worst direction)
    ratios = [np.linalg.norm(M @ e) / np.linalg.norm(e) for e in rng.normal(size=(200, M.shape[0]))]
    e = rng.normal(size=M.shape[0])
    for _ in range(300):
        e = M.T @ (M @ e)
        e /= np.linalg.norm(e)
        ratios.append(np.linalg.norm(M @ e))
    assert max(ratios) <= norm_2 * (1 + 1e-9)
    assert max(ratios) >= norm_2 * (1 - 1e-6)
    assert np.mean(ratios[:200]) < norm_2


@pytest.mark.parametrize("gain", [1e-300, 1e100])
def test_extreme_input_gains_give_figures_not_exceptions(gain):
    plant = double_integrator(1)
    scaled = StateSpace(plant.A, plant.B * gain, plant.C)
    # scaled alike: M = 0.2 I as for the paper plant (the scale cancels in G_a G_n^{-1})
    actual = StateSpace(0.8 * plant.A, plant.B * gain, plant.C)
    figures = paper_criterion(markov(actual, 100), markov(scaled, 100))
    assert_serialisable(figures)
    for name in FIGURES:
        assert getattr(figures, name).value == pytest.approx(0.2, abs=1e-9)
    # only the actual plant scaled: M = (1 - gain) I
    figures = paper_criterion(markov(scaled, 100), markov(plant, 100))
    assert_serialisable(figures)
    for name in FIGURES:
        assert getattr(figures, name).value == pytest.approx(abs(1 - gain), rel=1e-9)


def test_nominal_scaled_far_beyond_the_actual_is_overflow():
    h_n = markov(double_integrator(1), 20)
    figures = paper_criterion(h_n * 1e300, h_n * 1e-300)  # ratio 1e600
    assert_serialisable(figures)
    assert {getattr(figures, name).status for name in FIGURES} == {"overflow"}


def test_singular_first_markov_parameter_is_not_invertible():
    h = markov(double_integrator(1), 50)
    zero_first = h.copy()
    zero_first[0] = 0.0  # C B_d = 0: G_nominal is singular
    rank_one = h.copy()
    rank_one[0] = [[1.0, 2.0], [2.0, 4.0]]
    for h_n in (zero_first, rank_one):
        figures = paper_criterion(h, h_n)
        assert_serialisable(figures)
        assert {getattr(figures, name).status for name in FIGURES} == {"not_invertible"}


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_markov_parameters_are_overflow(bad):
    h = markov(double_integrator(1), 50)
    broken = h.copy()
    broken[-1, 0, 0] = bad
    for figures in (paper_criterion(broken, h), paper_criterion(h, broken)):
        assert_serialisable(figures)
        assert {getattr(figures, name).status for name in FIGURES} == {"overflow"}


def test_non_square_plant_has_no_inverse():
    h = np.ones((10, 2, 1))
    figures = paper_criterion(h, h)
    assert_serialisable(figures)
    assert figures.norm_2.status == "not_square"


def test_mismatched_shapes_are_a_value_error_naming_them():
    with pytest.raises(ValueError, match=r"\(10, 1, 1\) and \(9, 1, 1\)"):
        paper_criterion(np.ones((10, 1, 1)), np.ones((9, 1, 1)))


def non_minimum_phase(pole_gain: float, zero_gain: float) -> StateSpace:
    """(zero_gain s - 1) / (s^2 + 2 s + pole_gain): a right-half-plane zero at 1/zero_gain."""
    return StateSpace(
        np.array([[0.0, 1.0], [-pole_gain, -2.0]]), np.array([[0.0], [1.0]]),
        np.array([[-1.0, zero_gain]]),
    )  # fmt: skip


def test_non_minimum_phase_nominal_long_horizon_is_accurate():
    # nominal (s - 1)/(s + 1)^2: its sampled zero exp(0.01) = 1.01 makes G_nominal^{-1}
    # grow like 1.01^k, to 2e4 over N = 1000; cond(G_nominal) ~ 4e4 stays modest
    N, dt = 1000, 0.01
    plant, nominal = non_minimum_phase(1.2, 1.1), non_minimum_phase(1.0, 1.0)
    figures = paper_criterion(markov(plant, N, dt), markov(nominal, N, dt))
    assert_serialisable(figures)
    G_a, G_n = plant.discretize(dt).lifted(N), nominal.discretize(dt).lifted(N)
    M = np.eye(N) - np.linalg.solve(G_n.T, G_a.T).T
    assert figures.norm_inf.status == "ok"
    assert figures.norm_inf.value == pytest.approx(np.linalg.norm(M, np.inf), rel=1e-9)
    assert figures.norm_2.status == "ok"
    assert figures.norm_2.value > 1  # the NMP mismatch breaks eq. 47
    # D_a / D_n from the first rows
    assert figures.spectral_radius.value == pytest.approx(abs(1 - G_a[0, 0] / G_n[0, 0]), rel=1e-9)


def test_operator_figures_match_numpy_on_a_dense_operator():
    rng = np.random.default_rng(3)
    M = rng.normal(size=(40, 40)) / 10
    figures = operator_figures(M)
    assert_serialisable(figures)
    assert figures.norm_2.value == pytest.approx(np.linalg.norm(M, 2), rel=1e-12)
    assert figures.norm_inf.value == pytest.approx(np.linalg.norm(M, np.inf), rel=1e-12)
    rho = np.abs(np.linalg.eigvals(M)).max()
    assert figures.spectral_radius.value == pytest.approx(rho, rel=1e-10)
    assert figures.condition_nominal is None


@pytest.mark.parametrize("scale", [1e-300, 1e100, 1e300])
def test_operator_figures_survive_extreme_scales(scale):
    rng = np.random.default_rng(4)
    M = rng.normal(size=(30, 30))
    base = operator_figures(M)
    figures = operator_figures(M * scale)
    assert_serialisable(figures)
    for name in FIGURES:
        fig = getattr(figures, name)
        assert fig.status == "ok", fig.reason
        assert fig.value == pytest.approx(getattr(base, name).value * scale, rel=1e-12)


def test_operator_figures_beyond_the_float_range_are_overflow():
    M = np.full((4, 4), 1e308)
    figures = operator_figures(M)
    assert_serialisable(figures)
    assert figures.norm_inf.status == "overflow"
    assert operator_figures(np.array([[1.0, np.nan], [0, 1]])).norm_2.status == "overflow"
    assert operator_figures(np.ones((2, 3))).norm_2.status == "not_square"


def test_operator_figures_refuse_the_defective_eigenvalue_of_the_lifted_operator():
    # The dense paper operator: one eigenvalue 0.2 thirty times over, non-normal. eigvals
    # errs by O(1); the figure must be a status or within its stated accuracy.
    rng = np.random.default_rng(7)
    plant = random_plant(rng, 4, 2)
    nominal = StateSpace(plant.A * (1 + 0.3 * rng.normal(size=plant.A.shape)), plant.B, plant.C)
    M, dense = dense_figures(plant, nominal, 30)
    fig = operator_figures(M).spectral_radius
    naive = np.abs(np.linalg.eigvals(M)).max()
    assert abs(naive - dense["spectral_radius"]) > 1e-3 * dense["spectral_radius"]
    if fig.status == "ok":
        assert abs(fig.value - dense["spectral_radius"]) <= fig.accuracy * max(fig.value, 1)
    else:
        assert fig.status == "ill_conditioned"
    # an exactly lower-triangular operator is read off its diagonal
    L = np.tril(rng.normal(size=(50, 50)), -1) + 0.3 * np.eye(50)
    tri = operator_figures(L).spectral_radius
    assert tri.status == "ok" and tri.value == pytest.approx(0.3, rel=1e-15)


def test_never_raises_and_never_returns_a_non_finite_number_on_wild_data():
    # seeded fuzz: magnitudes from 1e-300 to 1e300, zeros, infinities, NaN, N = 1
    rng = np.random.default_rng(0)
    for _ in range(100):
        N, p = int(rng.integers(1, 8)), int(rng.integers(1, 3))
        pair = []
        for _ in range(2):
            h = rng.normal(size=(N, p, p)) * 10.0 ** rng.integers(-300, 300, size=(N, p, p))
            h[rng.random(size=h.shape) < 0.1] = 0.0
            if rng.random() < 0.05:
                h.flat[int(rng.integers(h.size))] = rng.choice([np.inf, -np.inf, np.nan])
            pair.append(h)
        assert_serialisable(paper_criterion(*pair))
        assert_serialisable(operator_figures(pair[0].reshape(N * p, p)[:p]))
        M = rng.normal(size=(N * p, N * p)) * 10.0 ** rng.integers(-300, 300, size=(N * p, N * p))
        assert_serialisable(operator_figures(M))
