"""The circle reference (paper eq. 1-3)."""

from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import quad

from ilctrack.core.reference import circle_angle, paper_circle


def theta_dot_eq1(t: float) -> float:
    return -3 * np.pi * t**2 / 250 + 3 * np.pi * t / 25  # paper eq. 1


@pytest.mark.parametrize("t", [0.0, 1.3, 2.5, 5.0, 7.7, 10.0])
def test_angle_is_eq1_integrated(t):
    expected, _ = quad(theta_dot_eq1, 0, t)
    assert circle_angle(np.array(t), 10.0) == pytest.approx(expected, abs=1e-12)


def test_circle_starts_and_ends_at_the_origin_and_passes_the_quarter_points():
    ref = paper_circle(100, 0.1)  # the defaults are the paper's
    assert ref.shape == (100, 2)
    np.testing.assert_allclose(ref[-1], [0, 0], atol=1e-12)  # t = 10 s
    np.testing.assert_allclose(ref[49], [-2, 0], atol=1e-12)  # t = 5 s: theta = pi
    np.testing.assert_allclose(np.hypot(ref[:, 0] + 1, ref[:, 1]), 1.0, atol=1e-12)
    # eq. 2-3 literally
    theta = circle_angle(0.1 * np.arange(1, 101), 10.0)
    np.testing.assert_allclose(ref, np.column_stack([np.cos(theta) - 1, np.sin(theta)]))


def test_figure_eight_is_a_lemniscate_at_rest_at_both_ends():
    from ilctrack.core.reference import figure_eight

    ref = figure_eight(200, 0.05, amplitude=(2.0, 1.0), center=(1.0, -1.0))
    x, y = ref[:, 0] - 1.0, ref[:, 1] + 1.0
    # Gerono: (y / (ay/2))^2 = 4 (x/ax)^2 (1 - (x/ax)^2) with ay/2 scaling: y = ay sin cos
    np.testing.assert_allclose((y / 1.0) ** 2, (x / 2.0) ** 2 * (1 - (x / 2.0) ** 2), atol=1e-12)
    np.testing.assert_allclose(ref[-1], [1.0, -1.0], atol=1e-12)  # back at the centre
    velocity = np.diff(np.vstack([[1.0, -1.0], ref]), axis=0) / 0.05
    assert np.abs(velocity[0]).max() < 0.05 and np.abs(velocity[-1]).max() < 0.05


def test_waypoint_path_passes_each_point_at_its_time_with_minimum_jerk_timing():
    from ilctrack.core.reference import minimum_jerk, waypoint_path

    points = np.array([[0.0, 0.0], [1.0, 2.0], [3.0, 2.0]])
    ref = waypoint_path(100, 0.1, points, np.array([0.0, 4.0, 10.0]))
    np.testing.assert_allclose(ref[39], [1.0, 2.0], atol=1e-12)  # t = 4 s
    np.testing.assert_allclose(ref[-1], [3.0, 2.0], atol=1e-12)
    # halfway through a segment, minimum jerk is exactly halfway along it
    np.testing.assert_allclose(ref[19], [0.5, 1.0], atol=1e-12)  # t = 2 s
    tau = np.linspace(0, 1, 11)
    s = minimum_jerk(tau)
    assert s[0] == 0 and s[-1] == 1 and np.all(np.diff(s) >= 0)
    # zero velocity and acceleration at the ends: s'(0) = s''(0) = 0 (finite differences)
    assert minimum_jerk(np.array([1e-4]))[0] < 1e-11


def test_csv_reference_relative_to_the_config_and_resampled(tmp_path):
    import yaml

    from ilctrack.config.load import load_config
    from ilctrack.core.reference import paper_circle
    from ilctrack.paper.configs import paper_config

    exact = paper_circle(100, 0.1)
    rows = ["t,x,y"]
    rows += [f"{0.1 * (k + 1)!r},{float(a)!r},{float(b)!r}" for k, (a, b) in enumerate(exact)]
    (tmp_path / "refs").mkdir()
    (tmp_path / "refs" / "circle.csv").write_text("\n".join(rows) + "\n")
    data = paper_config("ilc_qp")
    data["reference"] = {"kind": "csv", "path": "refs/circle.csv"}
    config = tmp_path / "c.yaml"
    config.write_text(yaml.safe_dump(data))
    from ilctrack.experiment.build import build_experiment

    cfg = load_config(config)
    np.testing.assert_allclose(build_experiment(cfg).problem.reference, exact, rtol=1e-15)
    assert Path(cfg.reference.path).is_absolute()
    # a path measured at other times needs resample
    fine_t = np.linspace(0.0, 10.0, 1001)
    grid = 0.1 * np.arange(1, 101)
    fine = [f"{float(t)!r},{float(np.interp(t, grid, exact[:, 0]))!r},0.0" for t in fine_t]
    (tmp_path / "refs" / "fine.csv").write_text("t,x,y\n" + "\n".join(fine) + "\n")
    data["reference"] = {"kind": "csv", "path": "refs/fine.csv"}
    config.write_text(yaml.safe_dump(data))
    import pytest as _pytest

    from ilctrack.config.load import ConfigError

    with _pytest.raises(ConfigError, match="reference.path: .*1001 samples, expected N = 100"):
        load_config(config)
    data["reference"]["resample"] = True
    config.write_text(yaml.safe_dump(data))
    ref = build_experiment(load_config(config)).problem.reference
    np.testing.assert_allclose(ref[:, 0], exact[:, 0], atol=1e-12)


def test_a_run_follows_a_figure_eight():
    from ilctrack.experiment.runner import run_experiment
    from tests.conftest import make_config

    cfg = make_config(
        "ilc_qp", "controller.init=zeros", reference={"kind": "figure_eight", "amplitude": [1, 1]}
    )
    result = run_experiment(cfg)
    assert result.status == "converged"
    np.testing.assert_allclose(result.error_history[1] / result.error_history[0], 0.2, rtol=1e-6)
