"""The frequency-domain ILC criterion, for laws whose learning filter L is time-invariant
(``LawSpec.operator.learning_filter``: ILC-PD, ILC-FIR).

With the update u_{k+1} = Q(u_k + gamma L e_k) and (L e)[t] = sum_j taps[j] e[t + lead - j],
the engineers' design criterion (Bristow, Tharayil and Alleyne 2006, "A survey of
iterative learning control", the frequency-domain condition for monotonic convergence) is

    max_w |Q(e^{jw}) (1 - gamma e^{jw lead} L(e^{jw}) P(e^{jw}))| < 1,

with L(e^{jw}) = sum_j taps[j] e^{-jwj}, P(e^{jw}) = sum_k h_k e^{-jwk} the frequency
response of the actual plant in the package's signal convention (h_k = C A^k B_d, the
Markov parameters that fill the lifted G, so P(e^{jw}) = C (I - A e^{-jw})^{-1} B_d), and
Q(e^{jw}) = |H(e^{jw})|^2 the gain of the zero-phase Q-filter (1 without one). For a MIMO
plant |.| is the largest singular value of I - gamma P Lambda (p x p) without a Q-filter,
and of |Q| (I - gamma Lambda P) (m x m) with one, Lambda = e^{jw lead} L(e^{jw}), the
frequency-domain forms of the error and input operators of
:mod:`ilctrack.criterion.contraction`.

How it relates to the finite trial (the operator check-contraction judges). The lifted
operator of a trial of N samples is a finite section of the Toeplitz operator whose
symbol is the expression above. A finite section's 2-norm never exceeds the symbol's
peak (it is a compression of multiplication by the symbol), and for a causal L (lead 0,
so every lifted matrix is block lower-triangular Toeplitz and their product is the
section of the product) with no Q-filter the lifted M is exactly that section: the
frequency criterion then implies the finite-trial criterion ||M||_2 < 1 (it is sufficient,
not necessary). With a lead (the last inputs cannot see errors past the trial's end) or a
Q-filter (its ends are padded), M differs from the section at the trial's ends, and the
frequency criterion approximates the finite-trial one: the transients at the trial's ends
can make either hold without the other. It is evaluated on a grid of frequencies in
(0, pi / dt) rad/s (the peak between grid points is not bounded), and where P has a pole
on the unit circle (an integrator) the magnitude grows without bound near it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

APPROXIMATION = {
    True: "exact bound: with a causal L and no Q-filter the trial's M is a finite section of "
    "this symbol's Toeplitz operator, so ||M||_2 <= the peak (sufficient, not necessary)",
    False: "approximation of the finite-trial criterion: a lead or a Q-filter changes M at the "
    "trial's ends, so the two can disagree",
}


@dataclass(frozen=True)
class FrequencyCriterion:
    """``magnitude[i]`` of the criterion at ``frequency_hz[i]``; ``peak`` its largest."""

    frequency_hz: np.ndarray  # (F,)
    magnitude: np.ndarray  # (F,)
    operator: str  # the expression, e.g. "|1 - e^{jw 2} L(e^{jw}) P(e^{jw})|"
    exact_bound: bool  # causal L, no Q-filter: peak >= ||M||_2 (module docstring)

    @property
    def peak(self) -> float:
        return float(np.max(self.magnitude))

    @property
    def peak_hz(self) -> float:
        return float(self.frequency_hz[int(np.argmax(self.magnitude))])

    @property
    def satisfied(self) -> bool:
        return bool(np.isfinite(self.peak) and self.peak < 1)

    @property
    def note(self) -> str:
        return APPROXIMATION[self.exact_bound]

    def to_dict(self) -> dict:
        finite = np.isfinite(self.peak)
        return {
            "operator": self.operator,
            "peak": self.peak if finite else None,
            "peak_hz": self.peak_hz if finite else None,
            "satisfied": self.satisfied,
            "exact_bound": self.exact_bound,
            "note": self.note,
            "points": int(self.frequency_hz.size),
        }


def plant_response(A: np.ndarray, B: np.ndarray, C: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """P(e^{jw}) = C (I - A e^{-jw})^{-1} B, ``(F, p, m)`` for ``omega`` ``(F,)`` rad/sample:
    the symbol of the lifted G (Markov parameters h_k = C A^k B on lag k). Infinite where
    I - A e^{-jw} is singular (a pole on the unit circle)."""
    n = A.shape[0]
    out = np.empty((omega.size, C.shape[0], B.shape[1]), dtype=complex)
    for i, w in enumerate(omega):
        system = np.eye(n) - A * np.exp(-1j * w)
        try:
            with np.errstate(all="ignore"):
                out[i] = C @ np.linalg.solve(system, B)
        except np.linalg.LinAlgError:
            out[i] = np.inf
    return out


def filter_response(taps: np.ndarray, lead: int, omega: np.ndarray) -> np.ndarray:
    """e^{jw lead} L(e^{jw}) = sum_j taps[j] e^{jw (lead - j)}, ``(F, m, p)``."""
    lags = lead - np.arange(taps.shape[0])
    phase = np.exp(1j * np.outer(omega, lags))  # (F, ntaps)
    return np.einsum("fj,jmp->fmp", phase, taps)


def frequency_criterion(
    A: np.ndarray,
    B: np.ndarray,
    C: np.ndarray,
    dt: float,
    taps: np.ndarray,
    lead: int,
    *,
    learning_gain: float = 1.0,
    q_gain=None,
    points: int = 1024,
    omega: np.ndarray | None = None,
) -> FrequencyCriterion:
    """The criterion of the module docstring for the discrete plant (A, B, C) at sample time
    ``dt``, ``taps`` ``(ntaps, m, p)`` with ``lead``, learning gain gamma and ``q_gain``
    (the Q-filter's gain as a function of frequency in Hz, or None). ``omega`` (rad/sample)
    defaults to ``points`` midpoints of (0, pi)."""
    if omega is None:
        omega = np.pi * (np.arange(points) + 0.5) / points
    omega = np.asarray(omega, dtype=float)
    P = plant_response(A, B, C, omega)  # (F, p, m)
    Lam = learning_gain * filter_response(np.asarray(taps, dtype=float), lead, omega)
    frequency_hz = omega / (2 * np.pi * dt)
    with np.errstate(all="ignore"):
        if q_gain is None:
            p = P.shape[1]
            symbol = np.eye(p) - P @ Lam  # error operator I - P Lambda
        else:
            m = P.shape[2]
            symbol = np.asarray(q_gain(frequency_hz))[:, None, None] * (np.eye(m) - Lam @ P)
    magnitude = np.full(omega.size, np.inf)
    finite = np.all(np.isfinite(symbol), axis=(1, 2))
    if np.any(finite):
        magnitude[finite] = np.linalg.svd(symbol[finite], compute_uv=False)[:, 0]
    shift = "" if lead == 0 else f"e^{{jw {lead}}} "
    gain = "" if learning_gain == 1.0 else f"{learning_gain:g} "
    if q_gain is None:
        operator = f"|1 - {gain}{shift}L(e^jw) P(e^jw)|"
    else:
        operator = f"|Q(e^jw) (1 - {gain}{shift}L(e^jw) P(e^jw))|"
    return FrequencyCriterion(
        frequency_hz=frequency_hz,
        magnitude=magnitude,
        operator=operator,
        exact_bound=lead <= 0 and q_gain is None,
    )
