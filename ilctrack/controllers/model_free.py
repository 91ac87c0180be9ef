"""Model-free ILC (paper section 3.4, eq. 37-43)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ilctrack.config import ILCMFController
from ilctrack.signals import time_reverse

RunTrial = Callable[[np.ndarray], np.ndarray]


class ModelFreeLaw:
    """Gradient ILC with the adjoint measured on the plant and a Barzilai-Borwein step::

        h_k = G*(e_k) = tau G tau e_k                       (eq. 39)
        u_{k+1} = u_k + alpha_k h_k                         (eq. 40)
        dh = h_k - h_{k-1},  du = u_k - u_{k-1}             (eq. 41-42)
        alpha_k = -dh^T du / dh^T dh   if dh^T du < 0,  else initial_step   (eq. 43)

    G is never read: ``tau G tau e`` is the time-reversed output of a trial run on the
    time-reversed error, minus the free response when x0 != 0 (measured once by a
    zero-input trial). That equals G^T e when every Markov parameter C A^k B is symmetric
    (the paper's plant). ``adjoint="per_channel"`` gives G^T e for any plant from
    ninputs * noutputs trials, each exciting one input with one reversed error channel.

    The paper prints du = e_k - e_{k-1} in eq. 42; ``step_difference="error"`` is that
    literal reading. With the input difference the step is the BB2 step of min ||e||^2 / 2.
    """

    def __init__(self, params: ILCMFController, run_trial: RunTrial, x0_is_zero: bool) -> None:
        self.params = params
        self._run_trial = run_trial
        self._free: np.ndarray | None = None
        self._measure_free = not x0_is_zero
        self._previous: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.steps: list[float] = []

    def _response(self, u: np.ndarray) -> np.ndarray:
        """G u, measured: one plant trial (less the free response d)."""
        y = self._run_trial(u)
        if self._measure_free:
            if self._free is None:
                self._free = self._run_trial(np.zeros_like(u))
            y = y - self._free
        return y

    def adjoint(self, e: np.ndarray) -> np.ndarray:
        """G*(e) of eq. 39, measured on the plant."""
        if self.params.adjoint == "reversed_trial":
            return time_reverse(self._response(time_reverse(e)))
        N, channels = e.shape
        h = np.zeros_like(e)
        for out in range(channels):
            reversed_error = time_reverse(e[:, out])
            for inp in range(channels):
                u = np.zeros_like(e)
                u[:, inp] = reversed_error
                # (G^T e)_inp = sum_out G_{out,inp}^T e_out,  G_{out,inp}^T = tau G_{out,inp} tau
                h[:, inp] += time_reverse(self._response(u)[:, out])
        return h

    def update(self, u: np.ndarray, e: np.ndarray) -> np.ndarray:
        h = self.adjoint(e)
        alpha = self.params.initial_step
        if self._previous is not None:
            u_prev, e_prev, h_prev = self._previous
            dh = (h - h_prev).reshape(-1)
            diff = (u - u_prev) if self.params.step_difference == "input" else (e - e_prev)
            curvature = float(dh @ diff.reshape(-1))
            if curvature < 0:
                alpha = -curvature / float(dh @ dh)
        self._previous = (u, e, h)
        self.steps.append(alpha)
        return u + alpha * h
