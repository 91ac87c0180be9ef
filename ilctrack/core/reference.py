"""Reference trajectories, sampled at t = dt, 2 dt, ..., N dt (see :mod:`ilctrack.core.signals`)."""

from __future__ import annotations

import numpy as np

# A CSV of samples (a reference, a disturbance) is read whole: at most this many bytes,
# and this many numbers (a 10^6 x 19 table, 160 MB as floats).
MAX_CSV_BYTES = 256 * 2**20
MAX_CSV_VALUES = 20_000_000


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


def figure_eight(
    N: int,
    dt: float,
    *,
    amplitude: tuple[float, float] = (1.0, 1.0),
    center: tuple[float, float] = (0.0, 0.0),
    laps: float = 1.0,
) -> np.ndarray:
    """x = cx + ax sin(theta), y = cy + ay sin(2 theta) / 2, ``(N, 2)`` at t = dt ... N dt,
    with the circle's timing :func:`circle_angle` (at rest at both ends)."""
    t = dt * np.arange(1, N + 1)
    theta = circle_angle(t, N * dt, laps)
    (ax, ay), (cx, cy) = amplitude, center
    return np.column_stack([cx + ax * np.sin(theta), cy + ay * np.sin(2 * theta) / 2])


def minimum_jerk(tau: np.ndarray) -> np.ndarray:
    """s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 on [0, 1]: 0 to 1 with zero velocity and
    acceleration at both ends (Flash and Hogan's minimum-jerk profile)."""
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10 - 15 * tau + 6 * tau**2)


def waypoint_path(N: int, dt: float, points: np.ndarray, times: np.ndarray | None) -> np.ndarray:
    """Straight segments between ``points`` ``(K, noutputs)`` reached at ``times`` ``(K,)``
    (default: evenly over the trial), minimum-jerk on each; ``(N, noutputs)`` at
    t = dt ... N dt."""
    points = np.asarray(points, dtype=float)
    K = len(points)
    times = np.linspace(0.0, N * dt, K) if times is None else np.asarray(times, dtype=float)
    t = dt * np.arange(1, N + 1)
    segment = np.clip(np.searchsorted(times, t, side="right") - 1, 0, K - 2)
    start, end = times[segment], times[segment + 1]
    s = minimum_jerk((t - start) / (end - start))[:, None]
    return points[segment] + s * (points[segment + 1] - points[segment])


def read_csv_reference(path: str, N: int, dt: float, noutputs: int, resample: bool) -> np.ndarray:
    """A reference ``(N, noutputs)`` from a CSV file: an optional header ``t,<names>``, then
    rows of ``t`` and ``noutputs`` values, read as :mod:`ilctrack.core.csvio` reads (``,`` ``;``
    tab, ``#`` comments); see :class:`ilctrack.config.experiment.CsvReference`.
    ValueError("reference.path: ...") naming the line."""
    from ilctrack.core import csvio

    try:
        table = csvio.read_table(path, header=None, source=path)
        if table.header_line is not None and table.columns[0] != "t":
            raise table.fail(
                table.header_line, f"the first column is {table.columns[0]!r}; expected t"
            )
        if table.width != noutputs + 1:
            raise table.fail(
                table.header_line or (table.rows[0][0] if table.rows else None),
                f"{table.width - 1} output columns, the model has {noutputs}",
            )
        values = table.numbers(list(range(noutputs + 1)))
        t, lines = values[:, 0], [n for n, _ in table.rows]
        t_y = dt * np.arange(1, N + 1)
        if resample:
            return csvio.resample(table, t, values[:, 1:], t_y)
        csvio.check_times(table, t, lines, t_y, hint="set reference.resample: true to interpolate")
    except csvio.CsvError as exc:
        raise ValueError(f"reference.path: {exc}") from None
    return values[:, 1:]
