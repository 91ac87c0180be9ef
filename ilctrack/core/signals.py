"""The one convention for signals in ilctrack.

A trial has ``N`` samples. Its input ``u`` is an array of shape ``(N, ninputs)`` and
its output ``y`` an array of shape ``(N, noutputs)``:

* ``u[k]`` is the input held over ``[k dt, (k+1) dt)`` (paper eq. 16: u_0 ... u_{N-1});
* ``y[k]`` is the output at ``t = (k+1) dt``, after ``u[0..k]`` acted (paper eq. 15:
  y_1 ... y_N). There is no ``y_0`` in a trial: it is fixed by ``x0`` and cannot be learned.

A reference ``r`` has the shape of ``y`` and the same timing, so the tracking error of a
trial is ``e = r - y`` (paper eq. 27). The lifted vectors ``U`` and ``Y`` of the paper
(eq. 14-16) are these arrays flattened time-major, ``U = u.reshape(-1)``, i.e.
``[u_0[0], u_0[1], u_1[0], ...]``; :func:`lift` and :func:`unlift` are the only conversions.
A history of ``K`` trials stacks them: ``(K, N, ninputs)`` and ``(K, N, noutputs)``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

NormKind = Literal["inf", "2", "rms"]


def lift(signal: np.ndarray) -> np.ndarray:
    """``(N, width)`` -> lifted vector ``(N * width,)``, time-major (paper eq. 15-16)."""
    return np.ascontiguousarray(signal).reshape(-1)


def unlift(vector: np.ndarray, width: int) -> np.ndarray:
    """Lifted vector ``(N * width,)`` -> ``(N, width)``; the inverse of :func:`lift`."""
    return np.asarray(vector).reshape(-1, width)


def error_norm(error: np.ndarray, norm: NormKind) -> float:
    """Size of a tracking error ``(N, noutputs)``.

    ``inf``: max |e| over samples and axes; ``2``: Euclidean norm of the lifted vector;
    ``rms``: root mean square over samples and axes.
    """
    e = np.asarray(error, dtype=float)
    if norm == "inf":
        return float(np.max(np.abs(e))) if e.size else 0.0
    if norm == "2":
        return float(np.linalg.norm(e.reshape(-1)))
    if norm == "rms":
        return float(np.sqrt(np.mean(e**2))) if e.size else 0.0
    raise ValueError(f"unknown norm {norm!r}")


def time_reverse(signal: np.ndarray) -> np.ndarray:
    """The time-reversal operator tau of paper eq. 39: ``tau s[k] = s[N-1-k]``."""
    return np.ascontiguousarray(signal[::-1])
