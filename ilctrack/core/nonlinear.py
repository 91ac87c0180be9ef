"""Nonlinear plants and models as ordinary differential equations (CasADi).

A model is ``dx/dt = f(x, u, p)``, ``y = h(x, p)`` with named states, inputs, outputs and
parameters (:class:`OdeModel`); ``f`` and ``h`` are CasADi Functions, so their Jacobians
come by automatic differentiation. Built from text by :meth:`OdeModel.from_expressions`
(the config's ``kind: ode``, parsed by :mod:`ilctrack.core.expressions`, never evaluated)
or from Python by :func:`ode_model` (the functions are traced once with symbols).

Discretisation (:class:`DiscreteOde`), zero-order hold: ``u[k]`` is held over
``[k dt, (k+1) dt)`` and ``x_{k+1} = F(x_k, u[k])`` is the classical fourth-order
Runge-Kutta method with ``M`` equal substeps of ``dt / M``, written out as one CasADi
expression. Why a fixed-step RK4 rather than an adaptive integrator (CVODES): the discrete
map is one compiled expression, evaluated over a trial by ``mapaccum`` (no per-step
solver set-up), deterministic, and its Jacobians dF/dx, dF/du are the *exact* derivatives
of the very map that is simulated, so the linearisation below agrees with the simulation
to rounding. The price is accuracy control by ``M``: by default ``M`` makes
``|df/dx(x0, 0)| dt / M <= RK4_STEP_SCALE`` (0.02, a local relative error near
``0.02^5 / 120 ~ 3e-11`` per substep for a linear mode), which tests hold to
``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-12) to 1e-6 on the recorded outputs. Stiff
models (fast modes far beyond the dynamics of interest) need large ``M``; ``substeps``
sets it. Signals follow :mod:`ilctrack.core.signals`: ``y[k] = h(x_{k+1})``.

Linearisation along a trajectory (:meth:`DiscreteOde.linearise`) gives the LTV model of
:mod:`ilctrack.core.ltv`: ``A_t = dF/dx(x_t, u_t)``, ``B_t = dF/du(x_t, u_t)`` and
``C_t = dh/dx(x_{t+1})``, so that ``dy[t] = C_t dx_{t+1}``, ``dx_{t+1} = A_t dx_t + B_t
du_t`` to first order.

Compiled evaluation (``compiled=True``, the config's ``compile: true``): the single-step
functions (the RK4 step ``F``, the output ``H`` and the linearisation step with its
Jacobians) are written out as C by CasADi's code generator, compiled by gcc into a shared
library and loaded with ``casadi.external``; ``map`` / ``mapaccum`` then call the compiled
step ``N`` times, so the compile covers one step, not a trial. The libraries are cached
on disk (:func:`compiled_function`). The symbolic ``F`` and ``H`` stay as they are (the
MPC and the NLP differentiate them); only numbers pass through the compiled ones, and the
arithmetic is the same sequence of IEEE operations, so results agree with the
interpreted path to rounding (tests/test_nonlinear_compiled.py: 1e-12).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import subprocess
import tempfile
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import casadi as ca
import numpy as np

from ilctrack.core.casadi_eval import dense_outputs, evaluate_into
from ilctrack.core.expressions import did_you_mean, parse_expression
from ilctrack.core.ltv import LTVModel
from ilctrack.core.models import StateSpace
from ilctrack.core.nonlinear_mpc import jit_compiler

# |df/dx| dt / M at most this for the default number of RK4 substeps (module docstring)
RK4_STEP_SCALE = 0.02
MIN_SUBSTEPS = 4
MAX_SUBSTEPS = 1000

# compiled single steps (module docstring): gcc flags, part of the cache key. -O1 as for
# the MPC's JIT (nonlinear_mpc.JIT_OPTIONS; -O2 and -O3 measured no faster on the arm, and
# slower to compile); no -ffast-math and no contraction into fused multiply-adds (gcc's
# default where the CPU has them), so gcc keeps CasADi's IEEE operations one by one and
# the compiled step equals the interpreted one to rounding.
COMPILE_FLAGS = ("-O1", "-ffp-contract=off", "-fPIC", "-shared")
NO_COMPILER = (
    "compile: no C compiler (gcc) on this machine to compile the model; remove compile "
    "(the model is then evaluated by CasADi's virtual machine)"
)


@dataclass(frozen=True, eq=False)
class OdeModel:
    """``dx/dt = f(x, u, p)``, ``y = h(x, p)``: CasADi Functions of column vectors
    ``x`` ``(nstates,)``, ``u`` ``(ninputs,)``, ``p`` ``(nparameters,)`` (in the order of
    ``parameters``); ``parameters`` holds their values."""

    states: tuple[str, ...]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    parameters: dict[str, float]
    f: ca.Function
    h: ca.Function

    @property
    def nstates(self) -> int:
        return len(self.states)

    @property
    def ninputs(self) -> int:
        return len(self.inputs)

    @property
    def noutputs(self) -> int:
        return len(self.outputs)

    @property
    def parameter_values(self) -> np.ndarray:
        return np.array([float(v) for v in self.parameters.values()])

    @classmethod
    def from_expressions(
        cls,
        *,
        states: Sequence[str],
        inputs: Sequence[str],
        parameters: Mapping[str, float],
        dynamics: Mapping[str, str | float],
        outputs: Mapping[str, str | float],
        definitions: Mapping[str, str | float] | None = None,
        field: str = "model",
    ) -> OdeModel:
        """The model whose ``dynamics`` (dx/dt, one expression per state, keyed by state)
        and ``outputs`` (one expression per output, keyed by its name) are text in the
        grammar of :mod:`ilctrack.core.expressions`; ``definitions`` are named
        intermediate expressions (a mass matrix entry, a friction torque), in order, each
        usable by the later ones, the dynamics and the outputs. ValueError("<field>.<part>:
        ...")."""
        dot = f"{field}." if field else ""  # field "" for a schema that prefixes its own
        definitions = dict(definitions or {})
        _declare(states, inputs, parameters, field, definitions)
        x = ca.SX.sym("x", len(states))
        u = ca.SX.sym("u", len(inputs))
        p = ca.SX.sym("p", len(parameters))
        symbols = {
            **{s: x[i] for i, s in enumerate(states)},
            **{s: u[i] for i, s in enumerate(inputs)},
            **{s: p[i] for i, s in enumerate(parameters)},
        }
        for name, text in definitions.items():
            symbols[name] = parse_expression(text, symbols, f"{dot}definitions.{name}")
        missing = [s for s in states if s not in dynamics]
        extra = [s for s in dynamics if s not in states]
        if extra:
            s = extra[0]
            raise ValueError(
                f"{dot}dynamics.{s}: {s!r} is not a state{did_you_mean(str(s), list(states))}; "
                f"the states are {', '.join(states)}"
            )
        if missing:
            raise ValueError(
                f"{dot}dynamics: no equation for the state{'s' if len(missing) > 1 else ''} "
                f"{', '.join(missing)}; give dx/dt for every state ({', '.join(states)})"
            )
        if not outputs:
            raise ValueError(f"{dot}outputs: needs at least one output expression")
        for name in outputs:
            if not isinstance(name, str) or not name.isidentifier():
                raise ValueError(f"{dot}outputs: {name!r} is not a valid output name")
        xdot = ca.vertcat(
            *[parse_expression(dynamics[s], symbols, f"{dot}dynamics.{s}") for s in states]
        )
        y = []
        for name, text in outputs.items():
            where = f"{dot}outputs.{name}"
            expression = parse_expression(text, symbols, where)
            used = [s for i, s in enumerate(inputs) if ca.depends_on(expression, u[i])]
            if used:
                raise ValueError(
                    f"{where}: an output may not use the input {used[0]!r} (itself or "
                    "through a definition): ilctrack measures y[k] one sample after u[k] "
                    "acted (no direct feedthrough)"
                )
            y.append(expression)
        return cls(
            states=tuple(states),
            inputs=tuple(inputs),
            outputs=tuple(outputs),
            parameters={k: float(v) for k, v in parameters.items()},
            f=ca.Function("f", [x, u, p], [xdot], ["x", "u", "p"], ["xdot"]),
            h=ca.Function("h", [x, p], [ca.vertcat(*y)], ["x", "p"], ["y"]),
        )

    # -- numeric views with the parameter values substituted ----------------------------

    @cached_property
    def _symbols(self) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
        x = ca.SX.sym("x", self.nstates)
        u = ca.SX.sym("u", self.ninputs)
        p = ca.DM(self.parameter_values) if self.parameters else ca.DM.zeros(0, 1)
        return x, u, self.f(x, u, p), self.h(x, p)

    @cached_property
    def _jacobians(self) -> ca.Function:
        x, u, xdot, y = self._symbols
        return ca.Function(
            "ode_jacobians", [x, u], [ca.jacobian(xdot, x), ca.jacobian(xdot, u), ca.jacobian(y, x)]
        )

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, ...]:
        """Continuous-time ``(df/dx, df/du, dh/dx)`` at ``(x, u)``, by automatic
        differentiation: ``(nstates, nstates)``, ``(nstates, ninputs)``, ``(noutputs,
        nstates)``."""
        A, B, C = self._jacobians(np.asarray(x, float), np.asarray(u, float))
        return np.array(A), np.array(B), np.array(C)

    def evaluate(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(f(x, u), h(x))`` at the parameter values, flat arrays."""
        xdot = self.f(np.asarray(x, float), np.asarray(u, float), self.parameter_values)
        y = self.h(np.asarray(x, float), self.parameter_values)
        return np.array(xdot).reshape(-1), np.array(y).reshape(-1)

    @cached_property
    def is_linear(self) -> bool:
        """Whether ``f = A x + B u`` and ``h = C x`` exactly: the Jacobians do not depend
        on ``(x, u)`` (symbolically) and ``f(0, 0) = 0``, ``h(0) = 0``."""
        x, u, xdot, y = self._symbols
        xu = ca.vertcat(x, u)
        jac = ca.vertcat(ca.vec(ca.jacobian(xdot, xu)), ca.vec(ca.jacobian(y, x)))
        if any(ca.depends_on(jac[i], xu) for i in range(jac.shape[0])):
            return False
        xdot0, y0 = self.evaluate(np.zeros(self.nstates), np.zeros(self.ninputs))
        return bool(np.all(xdot0 == 0) and np.all(y0 == 0))

    def state_space(self) -> StateSpace:
        """``(A, B, C)`` of a linear model (:attr:`is_linear`); ValueError otherwise."""
        if not self.is_linear:
            raise ValueError("the model is not linear: it has no state-space form")
        A, B, C = self.jacobians(np.zeros(self.nstates), np.zeros(self.ninputs))
        return StateSpace(A=A, B=B, C=C)

    def default_substeps(self, dt: float, x0: np.ndarray) -> int:
        """RK4 substeps for ``dt`` (module docstring): ``|df/dx(x0, 0)|_2 dt / M <=
        RK4_STEP_SCALE``, between MIN_SUBSTEPS and MAX_SUBSTEPS."""
        A, _, _ = self.jacobians(x0, np.zeros(self.ninputs))
        scale = float(np.linalg.norm(A, 2)) * dt if A.size else 0.0
        if not math.isfinite(scale):
            return MAX_SUBSTEPS
        return int(min(MAX_SUBSTEPS, max(MIN_SUBSTEPS, math.ceil(scale / RK4_STEP_SCALE))))

    def discretize(
        self,
        dt: float,
        *,
        substeps: int | None = None,
        x0: np.ndarray | None = None,
        compiled: bool = False,
    ) -> DiscreteOde:
        """The ZOH RK4 discretisation at ``dt`` (module docstring); ``substeps`` default
        from :meth:`default_substeps` at ``x0`` (default zeros); ``compiled``: evaluate
        through gcc-compiled single steps (module docstring; ValueError("compile: ...")
        without a C compiler)."""
        x0 = np.zeros(self.nstates) if x0 is None else np.asarray(x0, float)
        M = self.default_substeps(dt, x0) if substeps is None else int(substeps)
        if M < 1:
            raise ValueError(f"substeps: must be at least 1, got {M}")
        if compiled and jit_compiler() is None:
            raise ValueError(NO_COMPILER)
        return DiscreteOde(model=self, dt=float(dt), substeps=M, compiled=bool(compiled))


def _declare(states, inputs, parameters, field: str, definitions=()) -> list[str]:
    """Every declared name, or ValueError naming the field of a bad or repeated one."""
    dot = f"{field}." if field else ""
    seen: dict[str, str] = {}
    groups = (
        ("states", list(states)),
        ("inputs", list(inputs)),
        ("parameters", list(parameters)),
        ("definitions", list(definitions)),
    )
    from ilctrack.core.expressions import FUNCTIONS

    for part, names in groups:
        if part in ("states", "inputs") and not names:
            raise ValueError(f"{dot}{part}: needs at least one name")
        for name in names:
            if not isinstance(name, str) or not name.isidentifier():
                raise ValueError(f"{dot}{part}: {name!r} is not a valid name")
            if name in FUNCTIONS:
                raise ValueError(f"{dot}{part}: {name!r} is a function name; rename it")
            if name in seen:
                raise ValueError(f"{dot}{part}: {name!r} is declared twice (also in {seen[name]})")
            seen[name] = part
    for name, value in dict(parameters).items():
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(float(value))
        ):
            raise ValueError(f"{dot}parameters.{name}: must be a finite number, got {value!r}")
    return list(seen)


@dataclass(frozen=True, eq=False)
class DiscreteOde:
    """The ZOH discretisation of an :class:`OdeModel` at ``dt`` by RK4 with ``substeps``
    equal substeps (module docstring): ``x_{k+1} = F(x_k, u_k)``, ``y[k] = h(x_{k+1})``;
    ``compiled``: numbers pass through gcc-compiled single steps (module docstring)."""

    model: OdeModel
    dt: float
    substeps: int
    compiled: bool = False
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def nstates(self) -> int:
        return self.model.nstates

    @property
    def ninputs(self) -> int:
        return self.model.ninputs

    @property
    def noutputs(self) -> int:
        return self.model.noutputs

    @cached_property
    def F(self) -> ca.Function:
        """One ZOH step ``(x, u) -> x_next``: RK4, ``substeps`` substeps of dt/substeps."""
        x, u, _, _ = self.model._symbols
        p = ca.DM(self.model.parameter_values) if self.model.parameters else ca.DM.zeros(0, 1)
        f = self.model.f
        h = self.dt / self.substeps
        xk = x
        for _ in range(self.substeps):
            k1 = f(xk, u, p)
            k2 = f(xk + h / 2 * k1, u, p)
            k3 = f(xk + h / 2 * k2, u, p)
            k4 = f(xk + h * k3, u, p)
            xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return ca.Function("F", [x, u], [xk], ["x", "u"], ["x_next"])

    @cached_property
    def H(self) -> ca.Function:
        """``x -> y = h(x)`` at the parameter values."""
        x, _, _, y = self.model._symbols
        return ca.Function("H", [x], [y], ["x"], ["y"])

    @cached_property
    def _step_jacobians(self) -> ca.Function:
        x, u, _, _ = self.model._symbols
        x_next = self.F(x, u)
        return ca.Function("dF", [x, u], [ca.jacobian(x_next, x), ca.jacobian(x_next, u)])

    @cached_property
    def _linearisation_step(self) -> ca.Function:
        """``(x_t, u_t) -> (x_{t+1}, A_t, B_t, C_t, y[t])`` in one Function (the step, its
        Jacobians and the output and its Jacobian at ``x_{t+1}``), for ``mapaccum``: a
        linearisation along a trial is then one CasADi call that also simulates it."""
        x, u, _, _ = self.model._symbols
        x_next = self.F(x, u)
        y_next = self.H(x_next)
        jac_h = self._output_jacobian(x_next)
        return ca.Function(
            "linearisation_step",
            [x, u],
            [x_next, ca.jacobian(x_next, x), ca.jacobian(x_next, u), jac_h, y_next],
        )

    @cached_property
    def _output_jacobian(self) -> ca.Function:
        x, _, _, y = self.model._symbols
        return ca.Function("dH", [x], [ca.jacobian(y, x)])

    def _mapped(self, name: str, N: int, build: Callable[[int], ca.Function]) -> ca.Function:
        key = (name, N)
        if key not in self._cache:
            self._cache[key] = build(N)
        return self._cache[key]

    def _numeric(self, name: str) -> ca.Function:
        """The single-step Function ``name`` (``F``, ``H`` or ``_linearisation_step``) that
        numbers pass through: itself with dense outputs (:func:`dense_outputs`), or its
        compiled library when ``compiled``."""
        key = ("numeric", name)
        if key not in self._cache:
            function = dense_outputs(getattr(self, name))
            self._cache[key] = compiled_function(function) if self.compiled else function
        return self._cache[key]

    def compile_now(self) -> None:
        """Build the compiled libraries of every single-step Function (``F``, ``H``,
        ``_linearisation_step``) now, from the disk cache or by gcc, rather than on their
        first use inside a run: a compiler that fails says so before any trial.
        RuntimeError naming gcc's first error line; nothing when not ``compiled``."""
        if self.compiled:
            for name in ("F", "H", "_linearisation_step"):
                self._numeric(name)

    def compile_function(self, function: ca.Function) -> ca.Function:
        """``function`` (built from this model's ``F`` and ``H``, e.g. the MPC's condensed
        step) compiled as this model's single steps are: :func:`compiled_function`, the same
        flags and disk cache. For modules below this one that must not import it."""
        return compiled_function(function)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One step: ``x_{k+1} = F(x_k, u_k)``, a flat ``(nstates,)`` array."""
        F = self._numeric("F")
        return np.array(F(np.asarray(x, float), np.asarray(u, float))).reshape(-1)

    def output(self, x: np.ndarray) -> np.ndarray:
        """``h(x)``, a flat ``(noutputs,)`` array."""
        return np.array(self._numeric("H")(np.asarray(x, float))).reshape(-1)

    def outputs(self, states: np.ndarray) -> np.ndarray:
        """``h`` of every row of ``states`` ``(K, nstates)``: ``(K, noutputs)``."""
        states = np.asarray(states, float)
        if states.shape[0] == 0:
            return np.zeros((0, self.noutputs))
        H = self._mapped("H", states.shape[0], lambda K: self._numeric("H").map(K))
        y = np.empty((states.shape[0], self.noutputs))
        evaluate_into(H, [states], [y])
        return y

    def simulate(self, u: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States ``(N + 1, nstates)`` (``x_0 ... x_N``) and outputs ``(N, noutputs)``
        (``y[k] = h(x_{k+1})``) under the ZOH input ``u`` ``(N, ninputs)``; one
        ``mapaccum`` call over the trial."""
        u = np.asarray(u, float).reshape(-1, self.ninputs)
        N = u.shape[0]
        x = np.empty((N + 1, self.nstates))
        x[0] = x0
        if N:
            run = self._mapped("F", N, lambda K: self._numeric("F").mapaccum("trial", K))
            evaluate_into(run, [np.asarray(x0, float), u], [x[1:]])
        return x, self.outputs(x[1:])

    def linearise(self, u: np.ndarray, x0: np.ndarray) -> LTVModel:
        """The LTV model along the trajectory from ``x0`` under ``u`` (module docstring):
        ``A_t = dF/dx(x_t, u_t)`` ``(N, n, n)``, ``B_t = dF/du(x_t, u_t)`` ``(N, n, m)``,
        ``C_t = dh/dx(x_{t+1})`` ``(N, p, n)``, with the trajectory's states and outputs."""
        u = np.asarray(u, float).reshape(-1, self.ninputs)
        N = u.shape[0]
        n, m, p = self.nstates, self.ninputs, self.noutputs
        x = np.empty((N + 1, n))
        x[0] = x0
        if N == 0:
            empty = np.zeros
            return LTVModel(
                A=empty((0, n, n)),
                B=empty((0, n, m)),
                C=empty((0, p, n)),
                states=x,
                outputs=empty((0, p)),
            )
        # one mapaccum call: the trajectory and every Jacobian along it (speed: the
        # simulation is not run a second time)
        run = self._mapped(
            "linearise", N, lambda K: self._numeric("_linearisation_step").mapaccum(K)
        )
        # mapaccum concatenates the N blocks horizontally: a (rows, N cols) block matrix,
        # column-major, is in memory the C array (N, cols, rows) of the transposed blocks
        A, B, C = np.empty((N, n, n)), np.empty((N, m, n)), np.empty((N, n, p))
        y = np.empty((N, p))
        evaluate_into(run, [np.asarray(x0, float), u], [x[1:], A, B, C, y])
        A, B, C = (np.ascontiguousarray(M.transpose(0, 2, 1)) for M in (A, B, C))
        return LTVModel(A=A, B=B, C=C, states=x, outputs=y)


class Named:
    """The symbols of one group (states, inputs or parameters) for a traced function:
    ``x["theta"]``, ``x.theta`` and ``x[0]`` are the same CasADi symbol; ``len(x)`` and
    iteration work as for a sequence."""

    def __init__(self, names: Sequence[str], vector: ca.SX, what: str) -> None:
        self._names = list(names)
        self._vector = vector
        self._what = what

    def __getitem__(self, key: int | str) -> ca.SX:
        if isinstance(key, str):
            if key not in self._names:
                raise KeyError(f"no {self._what} {key!r}{did_you_mean(key, self._names)}")
            key = self._names.index(key)
        return self._vector[key]

    def __getattr__(self, name: str) -> ca.SX:
        if name.startswith("_"):
            raise AttributeError(name)
        try:
            return self[name]
        except KeyError as exc:
            raise AttributeError(str(exc)) from None

    def __len__(self) -> int:
        return len(self._names)

    def __iter__(self):
        return (self._vector[i] for i in range(len(self._names)))


def _as_vector(value, names: Sequence[str] | None, what: str) -> tuple[ca.SX, list[str]]:
    """A traced function's result (a sequence, a mapping by name, or one expression) as
    a column SX, with the names of its entries."""
    if isinstance(value, Mapping):
        keys = list(value)
        if names is not None and sorted(keys) != sorted(names):
            raise ValueError(f"{what}: returned entries {keys}, expected {list(names)}")
        order = list(names) if names is not None else keys
        return ca.vertcat(*[ca.SX(value[k]) for k in order]), order
    if isinstance(value, ca.SX | ca.MX | ca.DM | int | float):
        entries = [value[i] for i in range(value.shape[0])] if hasattr(value, "shape") else [value]
    else:
        entries = list(np.asarray(value, dtype=object).reshape(-1))
    entries = [ca.SX(e) for e in entries]
    keys = list(names) if names is not None else [f"y{i}" for i in range(len(entries))]
    if len(keys) != len(entries):
        raise ValueError(f"{what}: returned {len(entries)} entries, expected {len(keys)}")
    return ca.vertcat(*entries), keys


def ode_model(
    f: Callable,
    h: Callable,
    *,
    states: Sequence[str],
    inputs: Sequence[str],
    parameters: Mapping[str, float] | None = None,
    outputs: Sequence[str] | None = None,
) -> OdeModel:
    """An :class:`OdeModel` from Python functions ``f(x, u, p) -> dx/dt`` and
    ``h(x, p) -> y``, traced once with CasADi symbols (no numbers flow through them).

    ``x``, ``u`` and ``p`` are :class:`Named`: index by name (``x["theta"]``), attribute
    (``x.theta``) or position (``x[0]``). Write the equations with ordinary operators and
    the functions of ``casadi`` or ``numpy`` (``np.sin`` of a CasADi symbol is CasADi's sin).
    ``f`` returns one entry per state, as a sequence in the order of ``states`` or a
    mapping by state name; ``h`` a sequence (outputs named ``y0, y1, ...`` unless
    ``outputs`` names them) or a mapping by output name. Branching on a symbol's value
    (``if x[0] > 0``) cannot be traced: use ``casadi.if_else`` or ``sign``."""
    parameters = dict(parameters or {})
    _declare(states, inputs, parameters, "ode_model")
    x = ca.SX.sym("x", len(states))
    u = ca.SX.sym("u", len(inputs))
    p = ca.SX.sym("p", len(parameters))
    X, U, P = (
        Named(states, x, "state"),
        Named(inputs, u, "input"),
        Named(parameters, p, "parameter"),
    )
    with warnings.catch_warnings():
        # casadi 3.7+ announces a change in how numpy functions treat its values; for the
        # scalar symbols traced here np.sin(x) is casadi's sin either way
        warnings.filterwarnings("ignore", category=FutureWarning, module="casadi")
        xdot, _ = _as_vector(f(X, U, P), list(states), "ode_model f")
        y, output_names = _as_vector(
            h(X, P), None if outputs is None else list(outputs), "ode_model h"
        )
    if ca.depends_on(y, u):
        raise ValueError("ode_model h: h(x, p) may not depend on the inputs")
    return OdeModel(
        states=tuple(states),
        inputs=tuple(inputs),
        outputs=tuple(output_names),
        parameters={k: float(v) for k, v in parameters.items()},
        f=ca.Function("f", [x, u, p], [xdot], ["x", "u", "p"], ["xdot"]),
        h=ca.Function("h", [x, p], [y], ["x", "p"], ["y"]),
    )


# -- compiled single steps, cached on disk ---------------------------------------------


def compile_cache_dir() -> Path:
    """Where compiled models are kept: ``$ILCTRACK_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/ilctrack/compiled``, else ``~/.cache/ilctrack/compiled``."""
    if os.environ.get("ILCTRACK_CACHE_DIR"):
        return Path(os.environ["ILCTRACK_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "ilctrack" / "compiled"


def _compile_key(function: ca.Function, compiler: str) -> str:
    """sha256 of everything the library depends on: the Function's serialisation (its
    expression graph), the CasADi version, the compiler (its path and ``--version``
    line), the flags and the machine."""
    version = subprocess.run(
        [compiler, "--version"], capture_output=True, text=True, check=False
    ).stdout.splitlines()[:1]
    parts = [
        function.serialize(),
        ca.__version__,
        compiler,
        *version,
        *COMPILE_FLAGS,
        platform.machine(),
        platform.system(),
    ]
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()


def _file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _check_point(function: ca.Function) -> list[np.ndarray]:
    """Deterministic inputs in [-1, 1] for comparing a compiled Function with itself."""
    rng = np.random.default_rng(20261216)
    return [rng.uniform(-1.0, 1.0, function.size_in(i)) for i in range(function.n_in())]


def _agrees(compiled: ca.Function, function: ca.Function) -> bool:
    """Whether the loaded library computes ``function`` (same sizes, equal values at
    :func:`_check_point` to 1e-12 relative): a foreign library is not trusted blindly."""
    if compiled.n_in() != function.n_in() or compiled.n_out() != function.n_out():
        return False
    for i in range(function.n_in()):
        if compiled.size_in(i) != function.size_in(i):
            return False
    point = _check_point(function)
    for got, want in zip(compiled.call(point), function.call(point), strict=True):
        got, want = np.array(got, float), np.array(want, float)
        if got.shape != want.shape or not np.array_equal(np.isnan(got), np.isnan(want)):
            return False
        finite = np.isfinite(want)
        scale = max(1.0, float(np.max(np.abs(want[finite]), initial=0.0)))
        if not np.all(np.abs(got[finite] - want[finite]) <= 1e-12 * scale):
            return False
    return True


def _load(meta: Path, key: str, function: ca.Function) -> ca.Function | None:
    """The cached library if its record names ``key`` and the library file's digest, and
    it loads and agrees with ``function``; None otherwise (missing, corrupt, foreign)."""
    try:
        record = json.loads(meta.read_text())
        library = meta.parent / str(record.get("library"))
        if (
            record.get("key") != key
            or Path(str(record.get("library"))).name != record.get("library")
            or record.get("sha256") != _file_digest(library)
        ):
            return None
        compiled = ca.external(function.name(), str(library))
    except (OSError, ValueError, RuntimeError, AttributeError):
        return None
    return compiled if _agrees(compiled, function) else None


def _check_private(folder: Path) -> None:
    """A library in the cache is loaded into this process (its code runs): refuse a cache
    folder that another user owns or may write to (RuntimeError), as ssh does for its keys."""
    try:
        info = folder.stat()
    except FileNotFoundError:
        return  # made by this process, with the umask's mode
    if hasattr(os, "getuid") and info.st_uid != os.getuid():
        raise RuntimeError(f"the compile cache {folder} belongs to another user")
    if info.st_mode & 0o022:
        raise RuntimeError(
            f"the compile cache {folder} may be written by other users (mode "
            f"{info.st_mode & 0o777:o}); make it private (chmod go-w) or set ILCTRACK_CACHE_DIR"
        )


def _write_atomically(path: Path, data: bytes) -> None:
    """``data`` into ``path`` by a temporary file in the same folder and a rename, so a
    reader sees the old file or the whole new one, never a half-written one."""
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(handle, "wb") as out:
            out.write(data)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def compiled_function(function: ca.Function, *, cache_dir: Path | None = None) -> ca.Function:
    """``function`` compiled to C by CasADi's code generator and gcc (:data:`COMPILE_FLAGS`),
    loaded by ``casadi.external``: the same inputs and outputs, evaluated natively.

    Cached in ``cache_dir`` (default :func:`compile_cache_dir`) as ``<name>_<key>.json``,
    ``key`` from :func:`_compile_key`, a record naming the library
    ``<name>_<key>_<its sha256>.so`` (a rebuilt library gets a new file name: the dynamic
    loader keeps a loaded one by its name); a second process loads it without compiling.
    A cached entry is used only when its record names the key and the library's sha256,
    it loads, and it agrees with
    ``function`` at a check point (:func:`_agrees`); otherwise it is rebuilt. Both files
    are written atomically (a temporary file and a rename). ValueError(NO_COMPILER)
    without gcc; RuntimeError naming gcc's first error line if it fails."""
    compiler = jit_compiler()
    if compiler is None:
        raise ValueError(NO_COMPILER)
    folder = compile_cache_dir() if cache_dir is None else Path(cache_dir)
    key = _compile_key(function, compiler)
    stem = f"{function.name()}_{key[:32]}"
    meta = folder / f"{stem}.json"
    _check_private(folder)
    cached = _load(meta, key, function)
    if cached is not None:
        return cached
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="ilctrack-compile-") as work:
        source = Path(work) / f"{stem}.c"
        generator = ca.CodeGenerator(source.name, {"with_header": False})
        generator.add(function)
        generator.generate(f"{work}{os.sep}")
        built = Path(work) / f"{stem}.so"
        result = subprocess.run(
            [compiler, *COMPILE_FLAGS, str(source), "-o", str(built), "-lm"],
            capture_output=True,
            text=True,
            check=False,
        )
        if result.returncode != 0:
            first = next((line for line in result.stderr.splitlines() if line.strip()), "")
            raise RuntimeError(f"gcc failed on the model {function.name()}: {first}")
        data = built.read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    library = folder / f"{stem}_{digest[:16]}.so"
    _write_atomically(library, data)
    record = {
        "key": key,
        "function": function.name(),
        "library": library.name,
        "sha256": digest,
        "casadi": ca.__version__,
        "compiler": compiler,
        "flags": list(COMPILE_FLAGS),
    }
    _write_atomically(meta, json.dumps(record, indent=1).encode())
    compiled = ca.external(function.name(), str(library))
    if not _agrees(compiled, function):  # a compiler that changes the arithmetic
        raise RuntimeError(f"the compiled {function.name()} differs from CasADi's evaluation")
    return compiled
