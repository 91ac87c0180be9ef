"""The Q-filter and the learning gain (ilctrack.core.filters): zero phase, the designed gain,
u_{k+1} = Q(u_k + gamma du) for any law, off by default, and a lower noise floor."""

import numpy as np
import pytest
import scipy.signal
from conftest import make_config, make_law, one_update, shipped

from ilctrack.core.filters import QFilter, Robust, check_filter, robust
from ilctrack.experiment.runner import run_experiment
from ilctrack.results.metrics import Metrics


@pytest.mark.parametrize("frequency", [0.5, 2.0, 5.0, 12.0])
def test_the_filter_is_zero_phase_with_the_squared_butterworth_gain(frequency):
    dt, N = 0.01, 4000
    Q = QFilter(cutoff_hz=5.0, order=3, dt=dt)
    t = dt * np.arange(N)
    x = np.column_stack([np.sin(2 * np.pi * frequency * t), np.cos(2 * np.pi * frequency * t)])
    y = Q.apply(x)
    # |H|^2 from the analogue-prototype formula of a digital Butterworth (bilinear
    # transform: the frequency axis is warped by tan), independent of scipy's filter code
    warped = np.tan(np.pi * frequency * dt) / np.tan(np.pi * 5.0 * dt)
    gain = 1 / (1 + warped ** (2 * 3))
    assert Q.gain(frequency)[0] == pytest.approx(gain, rel=1e-9)
    middle = slice(500, N - 500)  # away from the padded ends
    # zero phase: the output is the input times a real gain, no shifted (quadrature) part
    np.testing.assert_allclose(y[middle], gain * x[middle], atol=1e-6)


def test_the_gain_at_the_cutoff_is_one_half():
    Q = QFilter(cutoff_hz=1.0, order=2, dt=0.02)
    assert Q.gain(1.0)[0] == pytest.approx(0.5, rel=1e-12)
    assert Q.gain(0.0)[0] == pytest.approx(1.0, rel=1e-12)


def test_padding_even_gives_zero_slope_and_constant_repeats_the_end():
    Q = QFilter(cutoff_hz=1.0, order=2, dt=0.02, padding="constant")
    u = np.ones((100, 1)) * 3.0
    np.testing.assert_allclose(Q.apply(u), u, atol=1e-12)  # DC gain 1, a constant is kept
    ramp = np.linspace(0, 1, 200)[:, None]
    odd = QFilter(1.0, 2, 0.02, "odd").apply(ramp)
    even = QFilter(1.0, 2, 0.02, "even").apply(ramp)
    step = ramp[1, 0] - ramp[0, 0]
    # odd extension keeps the end value and (nearly) the slope; even flattens the end
    assert abs(odd[0, 0]) < 1e-3 and abs(odd[1, 0] - odd[0, 0] - step) < 0.2 * step
    assert abs(even[1, 0] - even[0, 0]) < 0.2 * step
    np.testing.assert_allclose(odd[50:150], ramp[50:150], atol=1e-3)


def test_a_law_with_filter_and_gain_runs_q_of_u_plus_gamma_du():
    plain_cfg = make_config("ilc_qp")
    cfg = make_config(
        "ilc_qp", "controller.q_filter={cutoff_hz: 1.5, order: 2}", "controller.learning_gain=0.6"
    )
    Q = QFilter(1.5, 2, cfg.dt)
    rng = np.random.default_rng(0)
    u, e = rng.normal(size=(100, 2)), rng.normal(size=(100, 2))
    du = one_update(make_law(plain_cfg), u, e).plan - u
    law = robust(make_law(cfg), cfg.controller, cfg.dt)
    assert isinstance(law, Robust)
    np.testing.assert_allclose(one_update(law, u, e).plan, Q.apply(u + 0.6 * du), atol=1e-12)
    result = run_experiment(cfg)  # the runner applies it to every learning law
    e0 = result.reference - result.outputs[0]
    np.testing.assert_allclose(
        result.inputs[1],
        Q.apply(
            result.inputs[0]
            + 0.6 * (one_update(make_law(plain_cfg), result.inputs[0], e0).plan - result.inputs[0])
        ),
        atol=1e-9,
    )


def test_without_filter_or_gain_the_law_is_its_own():
    cfg = make_config("ilc_qp")
    law = make_law(cfg)
    assert robust(law, cfg.controller, cfg.dt) is law
    assert cfg.controller.q_filter is None and cfg.controller.learning_gain == 1.0


def test_a_cutoff_past_nyquist_or_a_filter_longer_than_the_trial_is_refused():
    from ilctrack.config.load import ConfigError

    with pytest.raises(ConfigError, match="controller.q_filter.cutoff_hz: must be below the Nyq"):
        make_config("ilc_qp", "controller.q_filter={cutoff_hz: 5.0}")  # dt = 0.1: 5 Hz
    with pytest.raises(ConfigError, match="controller.q_filter.order: an order-10 filter pads 33"):
        make_config("ilc_qp", "controller.q_filter={cutoff_hz: 1.0, order: 10}", "duration=3.0")
    assert check_filter(make_config("ilc_qp").controller.q_filter or _q(1.0), 0.1, 100) is None


def _q(cutoff_hz):
    from ilctrack.config.schema import QFilterConfig

    return QFilterConfig(cutoff_hz=cutoff_hz)


def test_the_filter_lowers_the_noise_floor_on_the_noisy_servo():
    plain = Metrics.of(run_experiment(shipped("servo_noisy", "controller.max_iterations=15")))
    filtered = Metrics.of(
        run_experiment(shipped("servo_noisy_filtered", "controller.max_iterations=15"))
    )
    assert filtered.error_floor.mean < plain.error_floor.mean
    assert filtered.noise_free_error_floor.mean < 0.8 * plain.noise_free_error_floor.mean
    assert plain.status == filtered.status == "max_iterations"


@pytest.mark.parametrize("order", [1, 2, 3, 4, 5])
@pytest.mark.parametrize("padding", ["even", "odd", "constant"])
def test_every_order_pads_the_documented_length_with_the_documented_extension(order, padding):
    # the trial extended by hand at each end over padlen = 3 (2 sections + 1) samples
    # (mirrored about the end sample, mirrored through the end value, or repeated), then
    # filtered forward and backward with nothing more added, is what Q.apply gives
    Q = QFilter(2.0, order, 0.02, padding)
    sections = (order + 1) // 2
    assert Q.padlen == 3 * (2 * sections + 1)
    x = np.random.default_rng(order).normal(size=(300, 2))
    L = Q.padlen
    head, tail = x[1 : L + 1][::-1], x[-L - 1 : -1][::-1]
    if padding == "odd":
        head, tail = 2 * x[:1] - head, 2 * x[-1:] - tail
    elif padding == "constant":
        head, tail = np.repeat(x[:1], L, 0), np.repeat(x[-1:], L, 0)
    extended = np.concatenate([head, x, tail])
    by_hand = scipy.signal.sosfiltfilt(Q.sos, extended, axis=0, padtype=None)[L:-L]
    np.testing.assert_allclose(Q.apply(x), by_hand, rtol=1e-12, atol=1e-12)
