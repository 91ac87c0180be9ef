"""Robustness for every learning law: a zero-phase Q-filter and a learning gain.

Whatever a learning law plans, u_k + du, the loop runs::

    u_{k+1} = Q(u_k + gamma du)

``gamma`` (``learning_gain``, 0 < gamma <= 1) shortens every step; Q (``q_filter``) is a
zero-phase low-pass: a digital Butterworth low-pass of ``order`` and ``cutoff_hz``
(scipy.signal.butter, second-order sections), run forward and then backward over the
trial (scipy.signal.sosfiltfilt). Running it both ways cancels the phase exactly and
squares the magnitude: the gain at frequency f is |H(f)|^2, 1 at 0 Hz and 1/2 (-6 dB) at
``cutoff_hz``. The ends of the trial are padded before filtering, over
3 * (2 * number of sections + 1) samples for every order (passed to sosfiltfilt, whose own
default is shorter by 3 for odd orders): ``padding: even`` (the
default) mirrors the trial about its end sample, so the filtered input has zero slope
there; ``odd`` mirrors it through the end value (scipy's default: keeps the end value and
slope); ``constant`` repeats the end sample. Even is the default because the last inputs
of a trial barely move its output: odd padding passes a ramp there unattenuated, and
under noise that ramp drifts from trial to trial (configs/servo_noisy_filtered.yaml,
4 Hz: error floor 0.13 with odd padding, 0.0073 with even, 0.0093 without a filter).

A filter trades accuracy for robustness: the learning of the frequencies it removes
stops, so the error converges to a floor set by what it passes (Bristow, Tharayil and
Alleyne 2006, Norrlof and Gunnarsson 2002), and noise above the cutoff is no longer
learned into the input. Both options are off by default (``q_filter: null``,
``learning_gain: 1``): a law's numbers are then its own.

:class:`Robust` wraps any learning controller (it is applied by the runner to every
``LawSpec.learning`` law); a closed-loop plan (a Policy) passes through unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ilctrack.core.protocol import Controller, Policy, Request, State, Trial, Update


@dataclass(frozen=True)
class QFilter:
    """The zero-phase low-pass Q: ``apply(u)`` filters ``(N, channels)`` along time."""

    cutoff_hz: float
    order: int
    dt: float
    padding: str = "even"

    # scipy.signal is imported inside the methods: it costs 0.6-0.9 s to import, and every
    # command that loads the law registry imports this module (issue 21).

    @property
    def sos(self) -> np.ndarray:
        # scipy.signal is imported where it is used: it brings scipy.stats, some 0.3 s, which
        # every command that imports the laws (a session's step) would otherwise pay
        import scipy.signal

        return scipy.signal.butter(self.order, self.cutoff_hz, fs=1 / self.dt, output="sos")

    @property
    def padlen(self) -> int:
        """Samples padded at each end: 3 (2 sections + 1), for every order."""
        return 3 * (2 * len(self.sos) + 1)

    def gain(self, frequency_hz: np.ndarray) -> np.ndarray:
        """The designed gain |H(f)|^2 of the forward-backward filter (zero phase)."""
        import scipy.signal

        _, h = scipy.signal.sosfreqz(self.sos, worN=np.atleast_1d(frequency_hz), fs=1 / self.dt)
        return np.abs(h) ** 2

    def apply(self, u: np.ndarray) -> np.ndarray:
        import scipy.signal  # lazily: scipy.signal brings scipy.stats, a second to import

        # scipy pads each end with `padlen` samples of the chosen extension; the length
        # is ours (scipy's default is shorter for odd orders), so it is the documented one
        return scipy.signal.sosfiltfilt(
            self.sos, u, axis=0, padtype=self.padding, padlen=self.padlen
        )


def check_filter(q_filter, dt: float, N: int) -> None:
    """ValueError naming the field when Q cannot be designed or applied on N samples."""
    nyquist = 0.5 / dt
    if q_filter.cutoff_hz >= nyquist:
        raise ValueError(
            f"controller.q_filter.cutoff_hz: must be below the Nyquist frequency "
            f"1 / (2 dt) = {nyquist:g} Hz, got {q_filter.cutoff_hz:g}"
        )
    Q = QFilter(q_filter.cutoff_hz, q_filter.order, dt, q_filter.padding)
    if N <= Q.padlen:
        raise ValueError(
            f"controller.q_filter.order: an order-{q_filter.order} filter pads {Q.padlen} "
            f"samples at each end, more than the trial's N = {N}: lower the order"
        )


class Robust:
    """A learning controller whose every open-loop plan u_k + du becomes
    Q(u_k + gamma du), then (``limits``, for laws that enforce them) clipped to the box."""

    def __init__(
        self,
        law: Controller,
        *,
        q_filter: QFilter | None,
        learning_gain: float,
        limits: tuple[float, float] | None = None,
    ) -> None:
        self.law = law
        self.q_filter = q_filter
        self.learning_gain = learning_gain
        self.limits = limits
        self.max_trials = law.max_trials

    def __getattr__(self, name: str):  # what the law precomputed (artifacts read it)
        return getattr(self.law, name)

    def start(self):
        return self.law.start()

    def requests(self, state: State, trial: Trial, measured) -> tuple[Request, ...]:
        return self.law.requests(state, trial, measured)

    def update(self, state: State, trial: Trial, measured) -> Update:
        update = self.law.update(state, trial, measured)
        plan = update.plan
        if isinstance(plan, Policy):
            return update
        plan = trial.u + self.learning_gain * (plan - trial.u)
        if self.q_filter is not None:
            plan = self.q_filter.apply(plan)
        if self.limits is not None:
            plan = np.clip(plan, *self.limits)
        return Update(plan, update.state, update.diagnostics)


def robust(controller: Controller, params, dt: float, limits=None) -> Controller:
    """``controller`` wrapped in :class:`Robust` when ``params`` (a LearningConfig) turns
    a filter or a gain on; otherwise ``controller`` itself."""
    q, gain = params.q_filter, params.learning_gain
    if q is None and gain == 1.0:
        return controller
    Q = None if q is None else QFilter(q.cutoff_hz, q.order, dt, q.padding)
    return Robust(controller, q_filter=Q, learning_gain=gain, limits=limits)
