"""Reference trajectories, sampled at t = dt, 2 dt, ..., N dt (see :mod:`ilctrack.signals`)."""

from __future__ import annotations

import numpy as np


def circle_angle(t: np.ndarray, duration: float, laps: float = 1.0) -> np.ndarray:
    """theta(t) = 2 pi laps (3 s^2 - 2 s^3), s = t / duration.

    Its derivative is the quadratic of paper eq. 1, zero at both ends; for duration 10 s
    and one lap it is exactly eq. 1: theta' = -3 pi t^2 / 250 + 3 pi t / 25.
    """
    s = np.asarray(t, dtype=float) / duration
    return 2.0 * np.pi * laps * (3.0 * s**2 - 2.0 * s**3)


def paper_circle(
    N: int,
    dt: float,
    *,
    radius: float = 1.0,
    center: tuple[float, float] = (-1.0, 0.0),
    laps: float = 1.0,
) -> np.ndarray:
    """The circle of paper eq. 1-3, ``(N, 2)``, at t = dt ... N dt."""
    t = dt * np.arange(1, N + 1)
    theta = circle_angle(t, N * dt, laps)
    cx, cy = center
    # paper eq. 2-3 (radius 1, centre (-1, 0)): p_x = cos(theta) - 1, p_y = sin(theta)
    return np.column_stack([cx + radius * np.cos(theta), cy + radius * np.sin(theta)])
