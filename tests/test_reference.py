"""The circle reference (paper eq. 1-3)."""

import numpy as np
import pytest
from scipy.integrate import quad

from ilctrack.reference import circle_angle, paper_circle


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
