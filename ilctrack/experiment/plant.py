"""The actual plant: the one place in ilctrack where "reality" happens.

:class:`SimulatedPlant` is a trial source (:class:`ilctrack.experiment.sources.TrialSource`):
it runs inputs open loop and policies closed loop on the actual model, and counts every trial.
Controllers see the nominal model; nothing but the trial loop holds a source.

Noise and disturbances (:class:`PlantDisturbance`, the config's ``disturbance:``) live
here and nowhere else. A trial of input ``u`` from initial state ``x0`` measures::

    x_0 = x0 + w0                          w0 ~ N(0, diag(x0_sigma^2)), fresh each trial
    x_{t+1} = A x_t + B (u_t + d_in[t] + v_in[t])
    y[t]    = C x_{t+1} + d_out[t] + v_out[t] + n[t]

(for a nonlinear plant, ``kind: ode``: ``x_{t+1} = F(x_t, u_t + d_in[t] + v_in[t])``, the
ZOH RK4 step of :mod:`ilctrack.core.nonlinear`, and ``h(x_{t+1})`` for ``C x_{t+1}``)

with ``d_in``, ``d_out`` the repeating disturbance (the same every trial), ``v_in``,
``v_out`` the trial-varying one and ``n`` the measurement noise (both white Gaussian,
fresh each trial). Every trial draws from one numpy Generator seeded with the config's
``seed``, in a fixed order (w0, v, n), so one seed gives one sequence of trials,
requests included. ``last_noise_free`` is the last trial's output without ``n``: what
the plant really did, for the noise-free error the runner records.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ilctrack.core.models import DiscreteStateSpace
from ilctrack.core.protocol import Policy

if TYPE_CHECKING:
    from ilctrack.core.nonlinear import DiscreteOde


@dataclass(frozen=True)
class PlantDisturbance:
    """The disturbance of a plant as arrays: ``input`` ``(N, ninputs)`` and ``output``
    ``(N, noutputs)`` repeat every trial (zeros for none); the sigmas are per channel."""

    input: np.ndarray
    output: np.ndarray
    input_sigma: np.ndarray  # (ninputs,) trial-varying, at the input
    output_sigma: np.ndarray  # (noutputs,) trial-varying, at the output
    noise_sigma: np.ndarray  # (noutputs,) measurement noise
    x0_sigma: np.ndarray  # (nstates,)

    @property
    def noisy(self) -> bool:
        return bool(np.any(self.noise_sigma > 0))


class SimulatedPlant:
    """Runs trials on the actual system (paper eq. 23-24 and 26), with the disturbance
    of the module docstring when one is given. A closed-loop policy measures the full
    state (the paper's MPC assumes it: no output disturbance, no noise) or, when it says
    so, the measured output (:meth:`run_closed_loop`)."""

    def __init__(
        self,
        model: DiscreteStateSpace | DiscreteOde,
        x0: np.ndarray,
        disturbance: PlantDisturbance | None = None,
        seed: int = 0,
    ) -> None:
        self._model = model
        self._x0 = np.asarray(x0, dtype=float)
        self.ninputs, self.noutputs = model.ninputs, model.noutputs
        self.trials = 0
        self.disturbance = disturbance
        self._rng = np.random.default_rng(seed)
        self.last_noise_free: np.ndarray | None = None

    def _draw(self, N: int):
        """(x0, input disturbance, output disturbance, noise) of one trial."""
        d = self.disturbance
        if d is None:
            return self._x0, 0.0, 0.0, 0.0
        rng = self._rng
        x0 = self._x0 + d.x0_sigma * rng.standard_normal(self._x0.shape)
        d_in = d.input + d.input_sigma * rng.standard_normal((N, self.ninputs))
        d_out = d.output + d.output_sigma * rng.standard_normal((N, self.noutputs))
        noise = d.noise_sigma * rng.standard_normal((N, self.noutputs))
        return x0, d_in, d_out, noise

    def run(self, u: np.ndarray) -> np.ndarray:
        self.trials += 1
        x0, d_in, d_out, noise = self._draw(u.shape[0])
        # A diverging iteration may overflow; the runner reports non-finite errors.
        with np.errstate(over="ignore", invalid="ignore"):
            _, y = self._model.simulate(u + d_in, x0)
            y = y + d_out
            self.last_noise_free = y
            return y + noise

    def run_closed_loop(self, policy: Policy, N: int) -> tuple[np.ndarray, np.ndarray]:
        """One trial under ``u_k = policy(k, measurement_k)``. What the policy measures is
        its ``measures`` attribute: ``"state"`` (the default, the paper's MPC) is the true
        x_k, free of noise; ``"output"`` is the measured output of x_k, i.e. the sample
        ``y[k-1]`` this trial records (noise and output disturbance included), and None at
        k = 0, before any output is measured (``ilctrack.core.observers``)."""
        self.trials += 1
        model = self._model
        x0, d_in, d_out, noise = self._draw(N)
        d_in = np.broadcast_to(d_in, (N, model.ninputs))
        measured_output = getattr(policy, "measures", "state") == "output"
        policy.reset()
        u = np.empty((N, model.ninputs))
        x = np.array(x0, dtype=float)
        states = np.empty((N, model.nstates))
        with np.errstate(over="ignore", invalid="ignore"):
            if measured_output:
                d_out = np.broadcast_to(d_out, (N, model.noutputs))
                noise = np.broadcast_to(noise, (N, model.noutputs))
                measurement = None
                for k in range(N):
                    u[k] = policy(k, measurement)
                    x = model.step(x, u[k] + d_in[k])
                    states[k] = x
                    # y[k], seen at k + 1
                    measurement = model.output(x) + d_out[k] + noise[k]
            else:
                for k in range(N):
                    u[k] = policy(k, x)
                    x = model.step(x, u[k] + d_in[k])
                    states[k] = x
            y = model.outputs(states) + d_out
            self.last_noise_free = y
            return u, y + noise
