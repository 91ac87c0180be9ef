"""``ilc_constrained``: ILC that respects the input limits. Each trial solves, on the
nominal model G::

    du_k = argmin ||e_k - G du||_Q^2 + ||du||_R^2 + ||u_k + du||_S^2
           s.t.  input_limits[0] <= u_k + du <= input_limits[1]
                 |(u_k + du)[t+1] - (u_k + du)[t]| <= rate_limit      (per sample, optional)
                 y_lo <= y_k + G du <= y_hi                          (optional, per sample)
    u_{k+1} = u_k + alpha du_k,   0 < alpha <= 1

Q = diag(q) over every sample (one weight per output), R, S one weight per input; the
predicted output y_k + G du is the nominal model's. The output bounds ``y_lo``, ``y_hi``
``(N, noutputs)`` (lifted time-major, :mod:`ilctrack.core.signals`) come from one of

* ``output_limits: [low, high]``: the same two numbers at every sample and output;
* ``output_bounds: {band: [below, above]}``: ``r - below <= y <= r + above`` about the
  reference r, ``below``, ``above`` >= 0 (one number, or one per output): "stay within
  1 mm of the path";
* ``output_bounds: {file: bounds.csv}``: any per-sample bounds, read by
  :func:`read_bounds_file` (a header ``t,low_<o>,high_<o>,...``, one row per output
  sample t = dt ... N dt).

They bound the nominal prediction of the next trial, not the plant's output (which the
law cannot know before it is run), and not trial 0 (the initial input); at a fixed point
(du = 0) the prediction is the measured y_k itself, so a run that converges ends with the
plant's output inside them. With ``output_bounds`` the bounds are the artifacts
``output_low``, ``output_high`` ``(N, noutputs)`` of the run (trials.npz).

u_k and u_k + du both lie in the box, so does u_k + alpha du. Trial 0 is the law's initial
input clipped to the box (the collocation plan is inside it already; a clipped ``init``
may break the rate limit in trial 0 only). With ``q_filter`` the filtered input is clipped
back into the box too.

``solver`` picks how the QP is solved (:mod:`ilctrack.core.constrained_qp`): ``daqp``
forms the dense Hessian once and solves each trial by DAQP's active set, warm-started;
``sparse`` keeps the nominal states as variables (a banded problem, memory and time linear
in N) and calls PIQP's sparse interior point directly; ``auto`` (the default) takes ``daqp`` up to
``DENSE_MAX_INPUTS`` lifted inputs and ``sparse`` above (the crossover measured in
``benchmarks/bench.py``, ``constrained_ilc``). ``clarabel | osqp | scs`` are the reference:
one cvxpy problem built once with e_k, u_k and y_k as Parameters (DPP) and re-solved,
warm-started, every trial. A failed solve (an empty constraint set reports ``infeasible``)
stops the run with status ``solver_failed`` and that solver status.

Fixed point: du = 0 is optimal at u* exactly when u* satisfies the variational
inequality  (S u* - G^T Q e(u*))^T (v - u*) >= 0  for every feasible v, with
e(u) = r - G_actual u - d the actual error (R does not enter). When G_actual = c G
(c > 0, the paper's setup: c = 0.8), G^T Q e = G_actual^T Q e / c and u* is the
minimiser of ||r - d - G_actual u||_Q^2 + c ||u||_S^2 over the feasible inputs: with
S = 0, the box-constrained least-squares optimum of the actual plant. In general u* is
that optimum only when G^T Q G_actual is a positive multiple of G_actual^T Q G_actual.
Diagnostics per update: ``step`` max |alpha du| and ``predicted_error`` the nominal
model's ||e_k - G du||_Q.

On a nonlinear nominal model (``kind: ode``) each update's QP is built on G_k, the dense
lifted LTV operator of the model linearised along the trajectory it predicts for u_k
(:meth:`~ilctrack.core.problem.TrackingProblem.G_at`; solver ``daqp`` or a cvxpy one:
the banded ``sparse`` formulation holds an LTI model and is refused), and its Hessian is
factored afresh. The linearisation is affine: ``y_n(u_k + du) = y_n(u_k) + G_k du +
O(|du|^2)``. The predicted output the bounds hold is ``y_k + G_k du``, that first-order
prediction of the nonlinear model plus the model's error on the trial just measured,
``y_k - y_n(u_k)`` (the same correction the cost's e_k carries): on an exact model it is
the nonlinear model's own output to first order, and at a fixed point it is the measured
output, as for an LTI model.
"""

from __future__ import annotations

from typing import ClassVar, Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from ilctrack.config.schema import LearningConfig, Levels, Number, Schema
from ilctrack.controllers.base import IterationOperator, LawDoc, LawSpec
from ilctrack.controllers.ilc_norm_optimal import check_levels, lifted_weights
from ilctrack.core.collocation import initial_input
from ilctrack.core.constrained_qp import (
    DENSE_MAX_INPUTS,
    MAX_SPARSE_VARIABLES,
    DenseConstrainedQP,
    SparseConstrainedQP,
    formulation,
)
from ilctrack.core.operators import DenseLifted
from ilctrack.core.problem import TrackingProblem
from ilctrack.core.protocol import State, Trial, Update
from ilctrack.core.signals import lift, unlift
from ilctrack.core.solve import SolverFailure, solve


class OutputBounds(Schema):
    """Per-sample bounds on the predicted output y_k + G du: a band about the reference,
    or a CSV file of low and high per output and sample."""

    band: tuple[Levels, Levels] | None = Field(
        None,
        description="[below, above]: the reference minus below to the reference plus above "
        "at every sample, each one number for every output or one per output (>= 0).",
    )
    file: str | None = Field(
        None,
        min_length=1,
        description="A CSV file of bounds: a header t,low_NAME,high_NAME,... (a pair for "
        "each output in order, NAME any label such as the output's name), then one row per "
        "output sample t = dt, 2 dt, ..., N dt; a relative path is relative to the config "
        "file.",
    )

    @field_validator("band")
    @classmethod
    def _holds_the_reference(cls, band):
        if band is None:
            return band
        for side, levels in zip(("below", "above"), band, strict=True):
            values = levels if isinstance(levels, list) else [levels]
            if any(v < 0 for v in values):
                raise ValueError(
                    f"{side} must be >= 0 (a negative one puts the reference itself outside "
                    f"the band), got {levels}"
                )
        return band

    @model_validator(mode="after")
    def _one_source(self) -> OutputBounds:
        if (self.band is None) == (self.file is None):
            given = "both" if self.band is not None else "neither"
            raise ValueError(f"give one of band or file, got {given}")
        return self


class ILCConstrainedConfig(LearningConfig):
    """Constrained ILC: a QP on the nominal model per trial, inside input_limits."""

    kind: Literal["ilc_constrained"] = "ilc_constrained"
    nonlinear_nominal: ClassVar[bool] = True  # see ScoredConfig: a QP per linearisation
    Q: Levels = Field(1.0, description="Error weight: one number or one per output (> 0).")
    R: Levels = Field(0.0, description="Input-change weight: one or one per input (>= 0).")
    S: Levels = Field(0.0, description="Input weight on u_k + du: one or one per input (>= 0).")
    alpha: Number = Field(1.0, gt=0, le=1, description="Step on du: u_{k+1} = u_k + alpha du.")
    rate_limit: Number | None = Field(
        None, gt=0, description="Bound on |u[t+1] - u[t]| per sample, every input; none."
    )
    output_limits: tuple[Number, Number] | None = Field(
        None, description="[min, max] on the predicted output y_k + G du, every output."
    )
    output_bounds: OutputBounds | None = Field(
        None,
        description="Per-sample bounds on the predicted output y_k + G du (instead of "
        "output_limits): {band: [below, above]} about the reference, or {file: bounds.csv}.",
    )
    solver: Literal["auto", "daqp", "sparse", "clarabel", "osqp", "scs"] = Field(
        "auto",
        description="daqp: the dense QP by DAQP's active set (N ninputs <= 4000); sparse: "
        "the states kept as variables, a banded QP by PIQP's sparse interior point (up to "
        f"{MAX_SPARSE_VARIABLES:,} variables N (nstates + ninputs)); auto: daqp up to "
        f"N ninputs = {DENSE_MAX_INPUTS['box']} with only input_limits, "
        f"{DENSE_MAX_INPUTS['general']} with rate or output limits, sparse above (the "
        "crossover measured in benchmarks/bench.py); "
        "clarabel | osqp | scs: the reference, one cvxpy problem (N ninputs <= 4000).",
    )

    @field_validator("output_limits")
    @classmethod
    def _ordered(cls, limits):
        if limits is not None and limits[0] > limits[1]:
            raise ValueError(f"min must not exceed max, got [{limits[0]}, {limits[1]}]")
        return limits

    @model_validator(mode="after")
    def _one_kind_of_output_bound(self) -> ILCConstrainedConfig:
        if self.output_limits is not None and self.output_bounds is not None:
            raise ValueError(
                "output_bounds: give output_limits (constant) or output_bounds (per sample), "
                "not both"
            )
        return self


Config = ILCConstrainedConfig  # the name every law module gives its config model

_BOUNDS_FIELD = "controller.output_bounds"


def read_bounds_file(path: str, N: int, dt: float, noutputs: int) -> tuple[np.ndarray, np.ndarray]:
    """The bounds ``(low, high)``, each ``(N, noutputs)``, of a CSV file read through
    :mod:`ilctrack.core.csvio` (``,`` ``;`` or tab, ``#`` comments, an optional
    ``# units:`` line). The columns::

        t, low_<o1>, high_<o1>, low_<o2>, high_<o2>, ...

    a header naming ``t`` first, then a pair for every output of the model in its order,
    ``low<suffix>`` and ``high<suffix>`` with one suffix per pair (``low_x,high_x``; for one
    output ``low,high`` will do). One row per output sample: ``t`` = dt, 2 dt, ..., N dt (the
    times of ``y``, :mod:`ilctrack.core.signals`), to 1e-6 dt. Every value finite and
    ``low <= high`` in every row. ValueError("controller.output_bounds.file: FILE: line L:
    ...") otherwise."""
    from ilctrack.core import csvio

    field = f"{_BOUNDS_FIELD}.file"
    try:
        text = csvio.read_text(path)
    except csvio.CsvError as exc:
        raise ValueError(f"{field}: cannot read {exc}") from None
    try:
        table = csvio.parse_table(text, source=path, header=True)
        columns = list(table.columns)
        example = ",".join(["t"] + [f"low_{j},high_{j}" for j in range(noutputs)])
        layout = (
            f"expected t, then low_<o>,high_<o> for each of the {noutputs} outputs "
            f"({2 * noutputs + 1} columns, e.g. {example})"
        )
        if columns[0] != "t" or len(columns) != 2 * noutputs + 1:
            raise table.fail(table.header_line, f"columns {','.join(columns)}; {layout}")
        for j in range(noutputs):
            low_name, high_name = columns[1 + 2 * j], columns[2 + 2 * j]
            if not (
                low_name.startswith("low")
                and high_name.startswith("high")
                and low_name[3:] == high_name[4:]
            ):
                raise table.fail(
                    table.header_line,
                    f"columns {low_name},{high_name} for output {j}: expected a pair "
                    f"low<suffix>,high<suffix> (such as low_{j},high_{j}); {layout}",
                )
        if not table.rows:
            raise table.fail(None, f"no rows; expected N = {N}, one per output sample")
        values = table.numbers(list(range(len(columns))), columns)
        lines = np.array([number for number, _ in table.rows])
        csvio.check_times(
            table,
            values[:, 0],
            lines,
            dt * np.arange(1, N + 1),
            hint="one row per output sample, t = dt ... N dt",
        )
        low, high = values[:, 1::2], values[:, 2::2]
        crossed = np.argwhere(low > high)
        if crossed.size:
            row, j = (int(i) for i in crossed[0])
            raise table.fail(
                int(lines[row]),
                f"{columns[1 + 2 * j]} = {low[row, j]:g} > {columns[2 + 2 * j]} = "
                f"{high[row, j]:g}: low must not exceed high",
            )
    except csvio.CsvError as exc:
        raise ValueError(f"{field}: {exc}") from None
    return low, high


def band_bounds(band, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(r - below, r + above)``, each ``(N, noutputs)`` like the reference ``r``, for
    ``band = [below, above]`` (each one number or one per output, >= 0 by the schema).
    ValueError("controller.output_bounds.band: ...") for a list of the wrong length."""
    noutputs = reference.shape[1]
    sides = []
    for name, levels in zip(("below", "above"), band, strict=True):
        if isinstance(levels, list) and len(levels) != noutputs:
            raise ValueError(
                f"{_BOUNDS_FIELD}.band: {name} has {len(levels)} values; give one number or "
                f"one per output ({noutputs})"
            )
        sides.append(np.broadcast_to(np.asarray(levels, dtype=float), (noutputs,)))
    below, above = sides
    return reference - below, reference + above


def output_bound_vectors(params: Config, problem: TrackingProblem):
    """The QP's output bounds ``(y_lo, y_hi)``, lifted ``(N noutputs,)`` time-major, from
    ``output_limits`` (every entry the same) or ``output_bounds`` (a band about the
    reference, or a file); None without either. ValueError naming the field for bounds
    that cannot be used."""
    N, p = problem.N, problem.nominal.noutputs
    if params.output_limits is not None:
        low, high = params.output_limits
        return np.full(N * p, float(low)), np.full(N * p, float(high))
    bounds = params.output_bounds
    if bounds is None:
        return None
    if bounds.band is not None:
        low, high = band_bounds(bounds.band, problem.reference)
    else:
        low, high = read_bounds_file(bounds.file, N, problem.dt, p)
    return lift(low), lift(high)


class ConstrainedLaw:
    def __init__(self, problem: TrackingProblem, params: Config) -> None:
        model, N = problem.nominal, problem.N
        m, p = model.ninputs, model.noutputs
        self.problem = problem
        self.G = problem.G
        self.init = params.init
        self.alpha = params.alpha
        self.solver = formulation(params.solver, N, m, p, _general_rows(params))
        self.limits = problem.input_limits
        self.max_trials = params.max_iterations + 1
        self._ninputs = m
        q = np.sqrt(lifted_weights(params.Q, p, N))
        r = np.sqrt(lifted_weights(params.R, m, N))
        s = np.sqrt(lifted_weights(params.S, m, N))
        self._q = q
        self.output_bounds = output_bound_vectors(params, problem)
        self.per_sample_bounds = params.output_bounds is not None  # shown as artifacts
        limits = {
            "N": N,
            "input_limits": self.limits,
            "rate_limit": params.rate_limit,
            "output_bounds": self.output_bounds,
        }
        self._limits = limits
        self._weights = (q, r, s)
        self._direct = None  # the QP without cvxpy (ilctrack.core.constrained_qp)
        if self.solver == "daqp":
            G = self._dense_G()
            try:
                self._direct = DenseConstrainedQP(G, q, r, s, **limits)
            except SolverFailure:  # G^T Q G + R + S singular (R = S = 0, G of low rank)
                if params.solver != "auto" or problem.linearised:
                    raise
                self.solver = "sparse"  # the interior point copes with a singular Hessian
        if self.solver == "sparse":
            self._direct = SparseConstrainedQP(model, q, r, s, **limits)
        elif self._direct is None:
            self._build_cvxpy(params, q, r, s)

    def _build_cvxpy(self, params: Config, q, r, s) -> None:
        """The reference: one cvxpy problem with Parameters e, u, y (DPP), compiled once."""
        import cvxpy as cp

        problem = self.problem
        N, m, p = problem.N, problem.nominal.ninputs, problem.nominal.noutputs
        self._e = cp.Parameter(N * p, name="e")
        self._u = cp.Parameter(N * m, name="u")
        self._y = cp.Parameter(N * p, name="y")
        self._du = cp.Variable(N * m, name="du")
        # the predicted output change G du as a variable of its own: the dense G enters
        # the problem once, not in the cost and the output bounds (N = 470: 20x faster)
        dy = cp.Variable(N * p, name="dy")
        u_next = self._u + self._du
        if problem.linearised:  # G_k changes every update: a Parameter (still DPP)
            self._G = cp.Parameter((N * p, N * m), name="G", value=self._dense_G())
            constraints = [dy == self._G @ self._du]
        else:
            constraints = [dy == self._dense_G() @ self._du]
        cost = cp.sum_squares(cp.multiply(q, self._e - dy))
        if np.any(r):
            cost += cp.sum_squares(cp.multiply(r, self._du))
        if np.any(s):
            cost += cp.sum_squares(cp.multiply(s, u_next))
        if self.limits is not None:
            constraints += [u_next >= self.limits[0], u_next <= self.limits[1]]
        if params.rate_limit is not None and N > 1:
            # time-major lifting: sample t of input i is entry t m + i
            rate = u_next[m:] - u_next[:-m]
            constraints += [rate <= params.rate_limit, rate >= -params.rate_limit]
        if self.output_bounds is not None:
            y_next = self._y + dy
            low, high = self.output_bounds
            constraints += [y_next >= low, y_next <= high]
        self._qp = cp.Problem(cp.Minimize(cost), constraints)

    def _dense_G(self) -> np.ndarray:
        """The dense G the QP holds: G_k's matrix on a nonlinear model (module docstring)."""
        if self.problem.linearised:
            return self.G.matrix if isinstance(self.G, DenseLifted) else self.G.model.lifted()
        return self.G.matrix if self.problem.dense else self.problem.nominal.lifted(self.problem.N)

    def _relinearise(self, u: np.ndarray) -> None:
        """The QP on G_k of the nonlinear model's linearisation along ``u`` (module
        docstring): the dense Hessian factored again, or cvxpy's G Parameter set."""
        G = self.problem.G_at(u)
        if G is self.G:
            return
        self.G = G
        if self.solver == "daqp":
            self._direct = DenseConstrainedQP(self._dense_G(), *self._weights, **self._limits)
        elif self._direct is None:
            self._G.value = self._dense_G()

    def start(self):
        u = initial_input(self.problem, self.init)
        if self.limits is not None:
            u = np.clip(u, *self.limits)
        return u, {"updates": 0}

    def requests(self, state: State, trial: Trial, measured):
        return ()

    def _solve(self, e, u, y, count: int, working_set=None) -> np.ndarray:
        """du of the QP for the lifted error, input and output of the last trial (DAQP
        starts from ``working_set``, the last update's, kept in the state)."""
        what = f"ILC-constrained update {count}"
        if self._direct is not None:
            return self._direct.solve(e, u, y, what, working_set)
        self._e.value, self._u.value, self._y.value = e, u, y
        solve(self._qp, self.solver, what)
        return np.asarray(self._du.value)

    def update(self, state: State, trial: Trial, measured) -> Update:
        count = int(state["updates"]) + 1
        e = lift(trial.e)
        if self.problem.linearised:
            self._relinearise(trial.u)
        du = self.alpha * self._solve(
            e, lift(trial.u), lift(trial.y), count, state.get("working_set")
        )
        u = trial.u + unlift(du, self._ninputs)
        if self.limits is not None:  # the solver meets the box to its tolerance; make it exact
            u = np.clip(u, *self.limits)
        if self.solver == "sparse":  # G du of the solve, from its states (no dense product)
            output_change = self._direct.output_change
        else:
            output_change = self.G.matvec(du / self.alpha)
        predicted = float(np.linalg.norm(self._q * (e - output_change)))
        next_state = {"updates": count}
        if self.solver == "daqp":  # DAQP's start for the next update (plain data)
            next_state["working_set"] = self._direct.working_set.copy()
        return Update(
            u, next_state, {"step": float(np.abs(du).max()), "predicted_error": predicted}
        )


def _general_rows(params: Config) -> bool:
    """Whether the QP has rows beyond the box (rate or output limits or bounds)."""
    return (
        params.rate_limit is not None
        or params.output_limits is not None
        or params.output_bounds is not None
    )


def check(params: Config, problem: TrackingProblem) -> None:
    model = problem.nominal
    check_levels(params.Q, model.noutputs, "controller.Q", "output")
    check_levels(params.R, model.ninputs, "controller.R", "input", positive=False)
    check_levels(params.S, model.ninputs, "controller.S", "input", positive=False)
    N, m, p = problem.N, model.ninputs, model.noutputs
    solver = formulation(params.solver, N, m, p, _general_rows(params))
    named = solver if solver == params.solver else f"{params.solver} ({solver})"
    if solver == "sparse":  # the states kept: memory linear in N
        variables = N * (model.nstates + m)
        if variables > MAX_SPARSE_VARIABLES:
            raise ValueError(
                f"duration: ilc_constrained with solver {named} has N (nstates + ninputs) = "
                f"{variables} variables for N = {N}; at most {MAX_SPARSE_VARIABLES}: shorten "
                "duration or lengthen dt"
            )
    else:  # daqp and cvxpy hold the dense lifted G and the dense Hessian
        DenseLifted.check_dense(N, m, p, f"ilc_constrained with solver {named}")
    if problem.linearised and solver == "sparse":
        raise ValueError(
            f"controller.solver: ilc_constrained with solver {named} keeps the states of an "
            "LTI nominal model in a banded QP; on a nonlinear nominal model each update's QP "
            "is on its LTV linearisation: use solver daqp (or clarabel, osqp, scs) within "
            f"the dense size (N ninputs <= {DENSE_MAX_INPUTS['general']})"
        )
    if problem.input_limits is None and not _general_rows(params):
        raise ValueError(
            "controller.kind: ilc_constrained needs a constraint: set input_limits, "
            "controller.rate_limit, controller.output_limits or controller.output_bounds"
        )
    output_bound_vectors(params, problem)  # a band of the wrong width, a file that fails


def build(params: Config, problem: TrackingProblem) -> ConstrainedLaw:
    return ConstrainedLaw(problem, params)


SPEC = LawSpec(
    kind="ilc_constrained",
    doc=LawDoc(
        label="ILC-C",
        summary="ILC as a constrained QP per trial: the input change the nominal model says "
        "best cancels the error inside the input (rate, output) limits",
        equation="u_{k+1} = u_k + alpha argmin{||e_k - G du||_Q^2 + ||du||_R^2 + ||u_k + du||_S^2 "
        ": u_k + du in input_limits, rate and output limits}",
        model_required="nominal model (G_nominal)",
        plant_access="one open-loop trial per update",
    ),
    config=Config,
    build=build,
    check=check,
    enforces_limits=True,
    # the per-sample output bounds (N, noutputs), for plots and checks; none for constant
    # output_limits (their two numbers are in the config)
    artifacts=lambda law: (
        {
            "output_low": unlift(law.output_bounds[0], law.problem.nominal.noutputs),
            "output_high": unlift(law.output_bounds[1], law.problem.nominal.noutputs),
        }
        if law.per_sample_bounds
        else {}
    ),
    operator=IterationOperator(
        none_because="du is the solution of a QP with inequality constraints, a piecewise "
        "linear map of e_k: no single L, so I - G_actual L does not exist",
    ),
)
