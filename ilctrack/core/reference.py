"""Reference trajectories, sampled at t = dt, 2 dt, ..., N dt (see :mod:`ilctrack.core.signals`)."""

from __future__ import annotations

import numpy as np

from ilctrack.core.files import UnreadableFile, read_text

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
    """A reference ``(N, noutputs)`` from a CSV file (header ``t,...``; see
    :class:`ilctrack.config.experiment.CsvReference`); ValueError("reference.path: ...") naming the line."""
    try:
        text = read_text(path, limit=MAX_CSV_BYTES, what="CSV file")
    except UnreadableFile as exc:
        raise ValueError(f"reference.path: {exc}") from None
    # Count first, allocate after: one row of noutputs + 1 numbers per line at most (and
    # the list of lines itself is 8 bytes a line: 256 MB of line breaks would be 2 GB).
    width = noutputs + 1
    count = text.count("\n") + 1
    if count * width > MAX_CSV_VALUES:
        raise ValueError(
            f"reference.path: {path}: {count} lines of {width} values; at most "
            f"{MAX_CSV_VALUES} values"
        )
    lines = text.splitlines()
    del text
    data = np.empty((len(lines), width))
    rows = 0
    header_seen = False
    for number, line in enumerate(lines, start=1):
        if not line.strip() or line.startswith("#"):
            continue
        cells = line.split(",")
        if not rows and not header_seen and cells[0].strip() == "t":
            if len(cells) != width:
                raise ValueError(
                    f"reference.path: {path}: line {number}: {len(cells) - 1} output columns, "
                    f"the model has {noutputs}"
                )
            header_seen = True
            continue
        if len(cells) != width:
            raise ValueError(
                f"reference.path: {path}: line {number}: expected t and {noutputs} finite values"
            )
        try:
            values = [float(c) for c in cells]
        except ValueError:
            raise ValueError(f"reference.path: {path}: line {number}: not a number") from None
        if not np.all(np.isfinite(values)):
            raise ValueError(
                f"reference.path: {path}: line {number}: expected t and {noutputs} finite values"
            )
        data[rows] = values
        rows += 1
    del lines
    data = data[:rows]
    t_y = dt * np.arange(1, N + 1)
    if resample:
        if len(data) < 2 or np.any(np.diff(data[:, 0]) <= 0):
            raise ValueError(f"reference.path: {path}: needs increasing times to resample")
        if data[0, 0] > t_y[0] + 1e-9 or data[-1, 0] < t_y[-1] - 1e-9:
            raise ValueError(
                f"reference.path: {path}: covers t = {data[0, 0]:g} ... {data[-1, 0]:g} s; "
                f"the trial needs {t_y[0]:g} ... {t_y[-1]:g}"
            )
        return np.column_stack(
            [np.interp(t_y, data[:, 0], data[:, j]) for j in range(1, len(data[0]))]
        )
    if len(data) != N or np.max(np.abs(data[:, 0] - t_y)) > 1e-6 * dt:
        raise ValueError(
            f"reference.path: {path}: {len(data)} samples; expected N = {N} at t = dt ... N dt "
            "(set reference.resample: true to interpolate)"
        )
    return data[:, 1:]
