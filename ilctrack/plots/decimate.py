"""Long trials drawn as what a figure can show: the M4 envelope per pixel column.

A 100,000-sample trial has far more samples than a figure has pixel columns; drawing every
sample cost 2.5 s of a 4.5 s run (issue 21). M4 (Jugel, Jerzak, Hackenbroich and Markl,
"M4: a visualization-oriented time series data aggregation", PVLDB 7(10), 2014) keeps, for
each of ``columns`` consecutive runs of samples (one per pixel column), the first and the
last sample and the samples where each channel takes its minimum and its maximum. A line
through the kept samples, in time order, covers in every column exactly the vertical range
the full line covers there (the min and the max are kept) and enters and leaves the column
where the full line does (the first and the last are kept): rasterised at up to
``columns`` columns it is the same picture. The kept samples are samples: nothing is
interpolated or averaged.

Short trials (at most ``4 * columns`` samples, the most M4 could keep) are returned
unchanged, so they are drawn exactly.

Signal layout as everywhere (:mod:`ilctrack.core.signals`): time along axis 0.
"""

from __future__ import annotations

import numpy as np

# Pixel columns assumed: more than any run figure has (7 in at 120 dpi is 840 columns), so
# the envelope holds for figures saved up to 2000 pixels wide.
COLUMNS = 2000


def envelope_indices(values: np.ndarray, columns: int = COLUMNS) -> np.ndarray:
    """Sorted indices of the samples M4 keeps from ``values`` ``(N,)`` or ``(N, channels)``:
    per run of ``ceil(N / columns)`` consecutive samples, the first, the last, and the
    argmin and argmax of each channel. All of ``0 ... N-1`` when ``N <= 4 columns``.

    Non-finite samples (a diverged trial) are kept too, wherever they are: an envelope
    must not hide them."""
    values = np.asarray(values, dtype=float)
    if values.ndim == 1:
        values = values[:, None]
    N = values.shape[0]
    if columns < 1:
        raise ValueError(f"columns must be >= 1, got {columns}")
    if N <= 4 * columns:
        return np.arange(N)
    width = -(-N // columns)  # samples per column
    buckets = -(-N // width)
    padded = np.empty((buckets * width, values.shape[1]))
    padded[:N] = values
    padded[N:] = values[-1]  # the last sample repeated: no new extremes
    blocks = padded.reshape(buckets, width, -1)
    starts = np.arange(buckets) * width
    with np.errstate(invalid="ignore"):
        low = np.nanargmin(np.where(np.isnan(blocks), np.inf, blocks), axis=1)
        high = np.nanargmax(np.where(np.isnan(blocks), -np.inf, blocks), axis=1)
    kept = [
        starts,
        np.minimum(starts + width - 1, N - 1),
        (starts[:, None] + low).ravel(),
        (starts[:, None] + high).ravel(),
        np.flatnonzero(~np.isfinite(values).all(axis=1)),
    ]
    return np.unique(np.minimum(np.concatenate(kept), N - 1))


def envelope(
    t: np.ndarray, values: np.ndarray, columns: int = COLUMNS
) -> tuple[np.ndarray, np.ndarray]:
    """``(t[kept], values[kept])`` with :func:`envelope_indices`: unchanged (the very
    arrays) for short trials."""
    values = np.asarray(values)
    if values.shape[0] <= 4 * columns:
        return t, values
    kept = envelope_indices(values, columns)
    return np.asarray(t)[kept], values[kept]
