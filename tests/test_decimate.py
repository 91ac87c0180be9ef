"""The M4 envelope of long trials (ilctrack.plots.decimate) and the run figures drawn from it:
every sample inside the envelope of its pixel column, short trials drawn exactly."""

import numpy as np
import pytest

from ilctrack.plots.decimate import envelope, envelope_indices


def columns_of(N: int, columns: int) -> list[np.ndarray]:
    """The sample indices of each column, written out independently of the module:
    consecutive runs of ceil(N / columns) samples."""
    width = -(-N // columns)
    return [np.arange(start, min(start + width, N)) for start in range(0, N, width)]


@pytest.mark.parametrize(
    "N,columns,channels,seed",
    [(5000, 100, 1, 0), (10_007, 37, 3, 1), (100_000, 2000, 2, 2), (4001, 1000, 1, 3)],
)
def test_every_sample_lies_in_its_columns_envelope(N, columns, channels, seed):
    rng = np.random.default_rng(seed)
    # a random walk with spikes: extremes anywhere inside the columns
    values = np.cumsum(rng.standard_normal((N, channels)), axis=0)
    values[rng.integers(0, N, 20)] += 50 * rng.standard_normal((20, channels))
    kept = envelope_indices(values, columns)
    assert np.all(np.diff(kept) > 0) and kept[0] == 0 and kept[-1] == N - 1
    assert len(kept) <= columns * (2 + 2 * channels)
    kept_set = set(kept.tolist())
    for idx in columns_of(N, columns):
        assert idx[0] in kept_set and idx[-1] in kept_set  # enters and leaves where it does
        mine = np.array([i for i in idx if i in kept_set])
        np.testing.assert_array_equal(values[mine].min(axis=0), values[idx].min(axis=0))
        np.testing.assert_array_equal(values[mine].max(axis=0), values[idx].max(axis=0))


def test_short_trials_are_returned_unchanged():
    rng = np.random.default_rng(4)
    for N in (1, 2, 100, 4000):
        t, y = np.arange(N) * 0.1, rng.standard_normal(N)
        t_kept, y_kept = envelope(t, y, columns=1000)
        assert t_kept is t and y_kept is y
        np.testing.assert_array_equal(envelope_indices(y, 1000), np.arange(N))


def test_non_finite_samples_are_kept():
    y = np.sin(np.arange(50_000) / 100.0)
    y[[17, 20_001, 49_998]] = [np.nan, np.inf, -np.inf]
    kept = envelope_indices(y, 100)
    assert {17, 20_001, 49_998} <= set(kept.tolist())


@pytest.mark.slow
def test_run_figures_draw_short_trials_exactly_and_long_ones_by_envelope():
    from ilctrack.config.load import validate
    from ilctrack.experiment.runner import run_experiment
    from ilctrack.paper.configs import paper_config
    from ilctrack.plots.runs import plot_inputs, plot_outputs, plot_path

    short = run_experiment(validate(paper_config("ilc_qp"), "short"))
    ax = plot_outputs(short).axes[0]
    line = next(li for li in ax.get_lines() if li.get_label().startswith("trial 3"))
    np.testing.assert_array_equal(line.get_xdata(), short.t_y)
    np.testing.assert_array_equal(line.get_ydata(), short.outputs[-1][:, 0])
    path = plot_path(short).axes[0].get_lines()
    np.testing.assert_array_equal(path[-1].get_xydata(), short.outputs[-1])

    data = paper_config("ilc_qp")
    data.pop("collocation")
    data["dt"] = 10.0 / 20_000  # N = 20,000, a plant not in the repo's configs
    data["plant"]["A"] = [[0, 0.7, 0, 0], [0, -0.3, 0, 0], [0, 0, 0, 1.2], [0, 0, 0, -0.1]]
    data["controller"] = {"kind": "ilc_pd", "init": "zeros", "max_iterations": 1, "kp": 0.0}
    data["controller"].update(kd=2.0, tolerance=1e-12)
    long = run_experiment(validate(data, "long"))
    u = long.inputs[-1]
    lines = plot_inputs(long).axes[0].get_lines()
    (step,) = [li for li in lines if li.get_label().startswith("a_x")]
    assert len(step.get_ydata()) < len(u) / 2
    assert step.get_ydata().min() == u[:, 0].min() and step.get_ydata().max() == u[:, 0].max()
    assert set(np.unique(step.get_ydata())) <= set(np.unique(u[:, 0]))
    y = long.outputs[-1][:, 1]
    line = plot_outputs(long).axes[1].get_lines()[-1]  # the last trial, drawn last
    kept_t, kept_y = np.asarray(line.get_xdata()), np.asarray(line.get_ydata())
    assert len(kept_y) < len(y) / 2
    at = np.searchsorted(long.t_y, kept_t)  # the kept points are samples, at their times
    np.testing.assert_array_equal(long.t_y[at], kept_t)
    np.testing.assert_array_equal(y[at], kept_y)
    assert kept_y.min() == y.min() and kept_y.max() == y.max()
