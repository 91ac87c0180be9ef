"""The convergence criterion for ILC (paper section 4.2, eq. 44-47), judged for the
configured law.

With du_k = L e_k the error of the next trial is e_{k+1} = (I - G_actual L) e_k (eq. 44).
ILC-QP has L = G_nominal^{-1} (eq. 45-46), so the paper's criterion is
||I - G_actual G_nominal^{-1}|| < 1 (eq. 47). Every law with a linear update declares its
L in its own module (``LawSpec.operator.learning_matrix``: ILC-LQR's L = -K, ILC-PD's bidiagonal
L, norm-optimal's (G^T Q G + R)^{-1} G^T Q, gradient's beta G^T), or that its L is
G_nominal^{-1} (``LawSpec.operator.inverts_nominal``: ILC-QP). The verdict and the exit code are
those of the configured law's own operator; eq. 47 is reported beside it as the paper's
criterion. The loop settings every learning law shares enter the operator too
(:mod:`ilctrack.core.filters`): with a learning gain gamma, L becomes gamma L; with a
Q-filter the update is u_{k+1} = Q(u_k + gamma L e_k), so the iteration is on the input,
u_{k+1} - u_k = Q (I - gamma L G_actual) (u_k - u_{k-1}), and the error converges to a
floor, not to zero (Bristow, Tharayil and Alleyne 2006, eq. 11). A law without a linear L
(model-free ILC's Barzilai-Borwein step, the constrained QP) and a controller that does not
learn (MPC, collocation) get the status ``not_applicable`` with the reason.

``mpc_ilc`` learns a feedforward on the closed loop under its MPC, so for it both G are
the lifted closed loops from the feedforward to the output (the actual plant and the
nominal model under the same MPC, :mod:`ilctrack.core.closed_loop`), and the law operator is
its learning law's ``I - T_actual L``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ilctrack.config.experiment import ExperimentConfig
from ilctrack.core.collocation import initial_input
from ilctrack.core.models import DiscreteStateSpace
from ilctrack.core.numerics import check_invertible_lifted, finite_markov
from ilctrack.core.operators import DenseLifted, SimulatedLifted
from ilctrack.core.solve import SolverFailure
from ilctrack.criterion.frequency import FrequencyCriterion, frequency_criterion
from ilctrack.criterion.norms import (
    DEFAULT_TOLERANCE,
    EPS,
    CriterionFigures,
    Figure,
    operator_criterion,
    operator_figures,
    paper_criterion,
)
from ilctrack.experiment.build import build_experiment

GUARANTEES = {
    "norm_2": "below 1: ||e||_2 falls at every trial, by at least this factor (monotonic)",
    "norm_inf": "below 1: max |e| falls at every trial, by at least this factor (monotonic)",
    "spectral_radius": "below 1: e -> 0 as trials go on (asymptotic only; it may grow first); "
    "at or above 1: some error grows without bound",
}
# With a Q-filter the law's operator acts on the change of the input (module docstring).
INPUT_GUARANTEES = {
    "norm_2": "below 1: ||u_{k+1} - u_k||_2 falls at every trial, by at least this factor: "
    "the input converges monotonically, the error to a floor set by Q",
    "norm_inf": "below 1: max |u_{k+1} - u_k| falls at every trial, by at least this factor",
    "spectral_radius": "below 1: the input converges (asymptotically only); at or above 1: "
    "some input grows without bound",
}
# Exit codes of check-contraction: the configured law's criterion holds, fails, cannot be
# stated, or does not exist for this law (2 is a bad config).
GUARANTEED, NOT_GUARANTEED, NOT_COMPUTABLE, NOT_APPLICABLE = 0, 1, 3, 4
VERDICT_CODES = {
    "guaranteed": GUARANTEED,
    "not_guaranteed": NOT_GUARANTEED,
    "not_computable": NOT_COMPUTABLE,
    "not_applicable": NOT_APPLICABLE,
}


@dataclass(frozen=True)
class OperatorNorms:
    """Figures of an iteration operator M, e_{k+1} = M e_k: each a number only when it is
    known to its stated accuracy (``figures`` holds the statuses and reasons)."""

    figures: CriterionFigures

    @property
    def norm_2(self) -> float | None:  # induced 2-norm, the largest singular value
        return self.figures.norm_2.value

    @property
    def norm_inf(self) -> float | None:  # induced inf-norm, the largest absolute row sum
        return self.figures.norm_inf.value

    @property
    def spectral_radius(self) -> float | None:  # the largest |eigenvalue|
        return self.figures.spectral_radius.value

    def items(self) -> list[tuple[str, Figure]]:
        f = self.figures
        return [
            ("norm_2", f.norm_2),
            ("norm_inf", f.norm_inf),
            ("spectral_radius", f.spectral_radius),
        ]

    def to_dict(self) -> dict:
        out: dict = {}
        for key, figure in self.items():
            out[key] = figure.value
            out[f"{key}_status"] = figure.status
            out[f"{key}_accuracy"] = figure.accuracy
            if figure.reason:
                out[f"{key}_reason"] = figure.reason
        return out


@dataclass(frozen=True)
class Verdict:
    """What check-contraction concludes for the configured law, and its exit code.

    ``status``: ``guaranteed`` (the 2-norm of the law's operator is below 1: monotonic
    convergence), ``not_guaranteed`` (it is 1 or more), ``not_computable`` (it cannot be
    stated to its accuracy, or the operator could not be formed) or ``not_applicable`` (no
    linear iteration operator: the law is not linear, or the controller does not learn).
    """

    status: str
    reason: str

    @property
    def exit_code(self) -> int:
        return VERDICT_CODES[self.status]


@dataclass(frozen=True)
class ContractionReport:
    paper: OperatorNorms  # I - G_actual G_nominal^{-1}, eq. 47: the paper's criterion
    law: str  # the controller the law operator belongs to
    law_operator: OperatorNorms | None  # the configured law's own operator, if it has one
    # what G is: "plant" (eq. 47 as printed), or "closed_loop" (mpc_ilc: G_actual and
    # G_nominal are the lifted closed loops under its MPC, from the feedforward to y), or
    # "linearisation" (a nonlinear plant or model: both linearised along trial 0, local)
    system: str = "plant"
    learner: str | None = None  # mpc_ilc: the learning law of its feedforward
    operator: str = ""  # the law's operator as an equation, e.g. "I - G_actual L"
    # what the operator maps: "error" (e_{k+1} = M e_k) or, with a Q-filter, "input"
    # (u_{k+1} - u_k = M (u_k - u_{k-1}))
    signal: str = "error"
    not_applicable: str = ""  # why the configured law has no linear iteration operator
    not_computable: str = ""  # why its operator could not be formed
    # for a law whose L is a time-invariant filter: |Q (1 - e^{jw lead} L P)| over frequency
    # (criterion.frequency), beside the finite-trial verdict, which it does not change
    frequency: FrequencyCriterion | None = None

    @property
    def verdict(self) -> Verdict:
        """The configured law's verdict: its own operator's induced 2-norm below 1."""
        if self.not_applicable:
            return Verdict("not_applicable", self.not_applicable)
        if self.law_operator is None:
            return Verdict("not_computable", self.not_computable)
        figure = self.law_operator.figures.norm_2
        if figure.value is None:
            return Verdict("not_computable", f"{figure.status}: {figure.reason}")
        what = "the error" if self.signal == "error" else "the change of the input"
        value, error = figure.value, (figure.accuracy or 0.0) * max(figure.value, 1.0)
        text = f"||{self.operator}||_2 = {beside_one(value)}"
        if abs(value - 1) <= error:
            return Verdict(
                "not_computable", f"{text} is within its stated accuracy {error:.1e} of 1"
            )
        if value < 1:
            return Verdict("guaranteed", f"{text} < 1: {what} falls at every trial")
        return Verdict(
            "not_guaranteed",
            f"{text} >= 1: {what} may grow (the spectral radius says whether it converges at all)",
        )

    @property
    def guaranteed(self) -> bool:
        """The configured law's operator has 2-norm below 1: monotonic convergence."""
        return self.verdict.status == "guaranteed"

    @property
    def paper_guaranteed(self) -> bool:
        """Eq. 47 in the induced 2-norm: monotonic convergence of ||e||_2 for ILC-QP."""
        return self.paper.norm_2 is not None and self.paper.norm_2 < 1

    @property
    def exit_code(self) -> int:
        return self.verdict.exit_code

    @property
    def meaning(self) -> dict[str, str]:
        """What each figure of the law's operator guarantees."""
        return GUARANTEES if self.signal == "error" else INPUT_GUARANTEES

    def to_dict(self) -> dict:
        """Strict-JSON data: a figure that cannot be stated is null, with its status. The
        top-level figures are eq. 47's (the paper's criterion, as before); ``status``,
        ``guaranteed``, ``reason`` and ``exit_code`` are the configured law's verdict."""
        verdict = self.verdict
        out = {
            **self.paper.to_dict(),
            "status": verdict.status,
            "guaranteed": self.guaranteed,
            "computable": verdict.status in ("guaranteed", "not_guaranteed"),
            "exit_code": verdict.exit_code,
            "reason": verdict.reason,
            "operator": self.operator or None,
            "signal": self.signal,
            "paper_criterion": {
                "operator": "I - G_actual G_nominal^-1 (paper eq. 47)",
                "guaranteed": self.paper_guaranteed,
                "computable": self.paper.norm_2 is not None,
            },
            "condition_nominal": self.paper.figures.condition_nominal,
            "method": self.paper.figures.method,
            "law": self.law,
            "system": self.system,
        }
        if self.learner is not None:
            out["learner"] = self.learner
        if self.system == "linearisation":
            out["per_update"] = PER_UPDATE_NOTE
        if self.law_operator is not None:
            law = self.law_operator
            out["law_operator"] = {
                **law.to_dict(),
                "guaranteed": law.norm_2 is not None and law.norm_2 < 1,
                "operator": self.operator,
                "signal": self.signal,
                "method": law.figures.method,
            }
        if self.frequency is not None:
            out["frequency"] = self.frequency.to_dict()
        out["meaning"] = self.meaning
        return out


def beside_one(value: float) -> str:
    """``value`` with 4 significant digits, or as many more as it takes not to read as 1."""
    for digits in range(4, 18):
        text = f"{value:.{digits}g}"
        if (float(text) < 1) == (value < 1) and (float(text) > 1) == (value > 1):
            return text
    return repr(value)


def iteration_operator(G_actual: np.ndarray, L: np.ndarray) -> np.ndarray:
    """M = I - G_actual L, so that e_{k+1} = M e_k for du_k = L e_k (eq. 44)."""
    return np.eye(G_actual.shape[0]) - G_actual @ L


def paper_operator(G_actual: np.ndarray, G_nominal: np.ndarray) -> np.ndarray:
    """I - G_actual G_nominal^{-1} (eq. 46) as a dense matrix, without forming the inverse
    (for tests and small cases; the figures come from ``criterion.paper_criterion``)."""
    # G_a G_n^{-1} = (G_n^{-T} G_a^T)^T
    return np.eye(G_actual.shape[0]) - np.linalg.solve(G_nominal.T, G_actual.T).T


def require_invertible_nominal(cfg: ExperimentConfig) -> None:
    """Refuse a config whose G_nominal cannot be inverted, for the criterion of eq. 47.

    Raises ValueError("dotted.field: problem"), like validation, when ninputs != noutputs,
    when C B_d of the nominal model is singular, or when G_actual or G_nominal overflows.
    (Above the dense size the figures come from the simulated operators.) An inverse that
    exists but cannot be applied accurately is not refused here: its figures come back
    ill_conditioned.
    """
    experiment = build_experiment(cfg)
    problem = experiment.problem
    if _nonlinear(experiment):
        _require_local(cfg, experiment)
        return
    check_invertible_lifted(
        problem.nominal, problem.N, "check-contraction", square=True, field="nominal.B"
    )
    finite_markov(experiment.actual_plant("check-contraction"), problem.N, "plant")


def needs_nominal_inverse(cfg: ExperimentConfig) -> bool:
    """Whether the configured law's own verdict needs G_nominal^{-1} (ILC-QP, eq. 47 itself,
    also as the learning law of mpc_ilc). Check-contraction refuses a nominal model it cannot
    invert only then; for any other law eq. 47 is reported with its status
    (``not_square``, ``not_invertible``) beside the law's own verdict."""
    from ilctrack.controllers import REGISTRY

    params = cfg.controller
    spec = REGISTRY[params.kind]
    learning = getattr(params, "learning", None)
    if spec.learns_on is not None and learning is not None:
        spec = REGISTRY[learning.kind]
    return spec.operator.inverts_nominal


def require_computable(cfg: ExperimentConfig) -> None:
    """What check-contraction needs before it starts: ValueError("dotted.field: problem")
    when the plant's Markov parameters overflow, or when the configured law's own criterion
    is eq. 47 and G_nominal cannot be inverted (:func:`require_invertible_nominal`)."""
    if needs_nominal_inverse(cfg):
        require_invertible_nominal(cfg)
        return
    experiment = build_experiment(cfg)
    if _nonlinear(experiment):  # the local criterion: linearisations, no Markov parameters
        _require_local(cfg, experiment)
        return
    finite_markov(experiment.actual_plant("check-contraction"), experiment.problem.N, "plant")


def _lifted_q_filter(q_filter, dt: float, N: int, channels: int) -> np.ndarray:
    """The Q-filter as a lifted ``(N channels, N channels)`` matrix, time-major: the filter
    is linear (forward-backward Butterworth with linear end padding), so its columns are
    the responses to unit impulses; it acts on each channel alike."""
    from ilctrack.core.filters import QFilter

    Q = QFilter(q_filter.cutoff_hz, q_filter.order, dt, q_filter.padding)
    per_channel = Q.apply(np.eye(N))  # column s: Q applied to the impulse at sample s
    return np.kron(per_channel, np.eye(channels))


def _scaled(model, gain: float):
    """``model`` with its output scaled by ``gain`` (so its G is gain G)."""
    from dataclasses import replace

    return replace(model, C=gain * model.C)


def _law_operator(spec, params, problem, plant, paper: OperatorNorms, markov) -> dict:
    """The configured law's iteration operator and its figures (module docstring), as the
    keyword arguments of :class:`ContractionReport`."""
    N = problem.N
    gamma = float(getattr(params, "learning_gain", 1.0))
    q_filter = getattr(params, "q_filter", None)
    gain_text = "" if gamma == 1.0 else f"{gamma:g} "
    if q_filter is None:
        operator, signal = f"I - {gain_text}G_actual L", "error"
    else:
        operator, signal = f"Q (I - {gain_text}L G_actual)", "input"
    if spec.operator.inverts_nominal:
        operator = operator.replace("L", "G_nominal^-1")
    result = {"operator": operator, "signal": signal}
    if not spec.operator.inverts_nominal and spec.operator.learning_matrix is None:
        return {**result, "law_operator": None, "operator": ""}
    if not problem.dense:
        if spec.operator.inverts_nominal and q_filter is None:
            # eq. 47 on the simulated operators (norms.operator_criterion): I - gamma G_a G_n^-1
            actual = SimulatedLifted(_scaled(plant, gamma), N)
            figures = operator_criterion(actual, SimulatedLifted(problem.nominal, N))
            return {**result, "law_operator": OperatorNorms(figures)}
        return {
            **result,
            "law_operator": None,
            "not_computable": f"the law's L is formed as a dense matrix only up to the dense "
            f"size; this trial (N = {N}) is above it",
        }
    markov_actual, markov_nominal = markov
    if spec.operator.inverts_nominal and q_filter is None:
        if gamma == 1.0:
            return {**result, "law_operator": paper}  # eq. 47 itself
        figures = paper_criterion(gamma * markov_actual, markov_nominal)  # I - gamma G_a G_n^-1
        return {**result, "law_operator": OperatorNorms(figures)}
    try:
        if spec.operator.inverts_nominal:
            L = _nominal_inverse(paper, markov_nominal)
        else:
            L = spec.operator.learning_matrix(params, problem)  # the law the run uses, du = L e
    except SolverFailure as failure:  # the law's own gain cannot be computed
        failed = Figure.failed("solver_failed", str(failure))
        figures = CriterionFigures(failed, failed, failed, None, "the law's L")
        return {**result, "law_operator": OperatorNorms(figures)}
    except _NotComputable as reason:
        return {**result, "law_operator": None, "not_computable": str(reason)}
    G_actual = plant.lifted(N)
    # du = L e - F u: a law that also feeds back its input (norm-optimal with S > 0)
    F = None if spec.operator.input_matrix is None else spec.operator.input_matrix(params, problem)
    with np.errstate(all="ignore"):
        if q_filter is None and F is None:
            M = iteration_operator(G_actual, gamma * L)
            block = problem.nominal.noutputs
        else:
            # on the input: u_{k+1} - u_k = Q (I - gamma (L G_actual + F)) (u_k - u_{k-1})
            inner = L @ G_actual if F is None else L @ G_actual + F
            M = np.eye(L.shape[0]) - gamma * inner
            if q_filter is not None:
                M = _lifted_q_filter(q_filter, problem.dt, N, problem.nominal.ninputs) @ M
            block = problem.nominal.ninputs
    if F is not None:
        gain = gain_text
        result = {
            "operator": f"Q (I - {gain}(L G_actual + F))"
            if q_filter is not None
            else f"I - {gain}(L G_actual + F)",
            "signal": "input",
        }
    return {**result, "law_operator": OperatorNorms(operator_figures(M, block=block))}


class _NotComputable(Exception):
    """The law's operator cannot be formed accurately; the message says why."""


def _nominal_inverse(paper: OperatorNorms, markov_nominal: np.ndarray) -> np.ndarray:
    """G_nominal^{-1} as a dense lifted matrix (from its Markov parameters by block forward
    substitution), only where eq. 47's figures were computable to their accuracy: the same
    conditioning bounds the inverse's use here."""
    from ilctrack.criterion.norms import inverse_markov_parameters, lifted_toeplitz

    if paper.norm_2 is None:
        raise _NotComputable(
            "ILC-QP with a Q-filter needs G_nominal^-1, and eq. 47 is not computable to its "
            f"accuracy ({paper.figures.norm_2.status})"
        )
    inverse = inverse_markov_parameters(markov_nominal)
    if inverse is None:
        raise _NotComputable("the Markov parameters of G_nominal^-1 overflow")
    return lifted_toeplitz(inverse)


def _nonlinear(experiment) -> bool:
    """Whether the plant or the nominal model is nonlinear (kind: ode)."""
    plant = experiment.actual_plant("check-contraction")
    return experiment.problem.linearised or not isinstance(plant, DiscreteStateSpace)


def _trial_zero_input(cfg: ExperimentConfig, problem) -> np.ndarray:
    return initial_input(problem, getattr(cfg.controller, "init", "zeros"))


def _require_local(cfg: ExperimentConfig, experiment) -> None:
    """What the local criterion needs: a square, dense G whose linearisation along trial
    0's input is invertible (every C_t B_t), and a law that learns on the plant itself."""
    problem = experiment.problem
    m, p, N = problem.nominal.ninputs, problem.nominal.noutputs, problem.N
    if experiment.spec.learns_on is not None:
        raise ValueError(
            f"controller.kind: check-contraction is not computed for {cfg.controller.kind} "
            "on a nonlinear model: it learns on the closed loop under its MPC, which "
            "check-contraction does not linearise (the run learns on that loop's linearisation)"
        )
    if m != p:
        raise ValueError(
            f"controller.kind: check-contraction needs G_nominal square, ninputs = noutputs, "
            f"got {m} inputs and {p} outputs"
        )
    DenseLifted.check_dense(N, m, p, "check-contraction on a nonlinear model")
    if problem.linearised:
        problem.G_at(_trial_zero_input(cfg, problem)).model.markov_check()


def _local_report(cfg: ExperimentConfig, experiment) -> ContractionReport:
    """Eq. 47 on the linearisations along trial 0: ``M = I - G_a G_n^{-1}`` with ``G_a``
    the plant's and ``G_n`` the nominal model's lifted LTV operator, each linearised along
    its own trajectory under trial 0's input (the law's initial input) from its x0 (an
    LTI model's G as it is). Local: it says what an ILC-QP update does to small errors
    near that trajectory, not what happens far from it. ``M`` is block lower triangular
    (causality): its blocks above the diagonal are set to their exact zero, and its
    spectral radius is the largest |eigenvalue| of the diagonal blocks
    ``I - D_a,t D_n,t^{-1}``, ``D_t = C_t B_t``."""
    _require_local(cfg, experiment)
    problem = experiment.problem
    N, m = problem.N, problem.nominal.ninputs
    u0 = _trial_zero_input(cfg, problem)
    plant = experiment.actual_plant("check-contraction")
    with np.errstate(all="ignore"):
        if isinstance(plant, DiscreteStateSpace):
            G_actual = plant.lifted(N)
        else:
            G_actual = plant.linearise(u0, experiment.plant_x0).lifted()
        G_nominal = problem.G_at(u0).matrix
        M = paper_operator(G_actual, G_nominal)
    blocks = M.reshape(N, m, N, m)
    upper = np.triu_indices(N, 1)
    blocks.transpose(0, 2, 1, 3)[upper] = 0.0  # exact zeros of a causal operator
    norms = operator_figures(blocks.reshape(N * m, N * m))
    diagonal = np.arange(N)
    Da = G_actual.reshape(N, m, N, m)[diagonal, :, diagonal, :]
    Dn = G_nominal.reshape(N, m, N, m)[diagonal, :, diagonal, :]
    with np.errstate(all="ignore"):
        step = np.eye(m) - np.linalg.solve(Dn.transpose(0, 2, 1), Da.transpose(0, 2, 1)).transpose(
            0, 2, 1
        )
        radius = float(np.abs(np.linalg.eigvals(step)).max())
        cond_D = float(np.linalg.cond(Dn).max())
    spectral = Figure.bounded(
        radius,
        m * EPS * cond_D * max(radius, 1.0),
        DEFAULT_TOLERANCE,
        f"cond D_n {cond_D:.1e}",
        "spectral radius",
    )
    figures = CriterionFigures(
        norms.norm_2,
        norms.norm_inf,
        spectral,
        None,
        "linearisations along trial 0's input (local): dense SVD and row sums of "
        "I - G_a G_n^-1, eigenvalues of its diagonal blocks",
    )
    paper = OperatorNorms(figures)
    if experiment.spec.operator.inverts_nominal:  # ILC-QP: its operator is eq. 47 itself
        return ContractionReport(
            paper=paper,
            law=cfg.controller.kind,
            law_operator=paper,
            system="linearisation",
            operator="I - G_actual G_nominal^-1 (linearised, local)",
        )
    if not experiment.spec.learning or not experiment.spec.operator.linear:
        why = experiment.spec.operator.none_because or "it does not learn from trial to trial"
        return ContractionReport(
            paper=paper,
            law=cfg.controller.kind,
            law_operator=None,
            system="linearisation",
            not_applicable=f"{cfg.controller.kind}: {why}",
        )
    return ContractionReport(
        paper=paper,
        law=cfg.controller.kind,
        law_operator=None,
        system="linearisation",
        not_computable=(
            f"{cfg.controller.kind}'s own operator is not formed on the linearisations of a "
            "nonlinear model; the local eq. 47 figures (ILC-QP's operator) are beside it"
        ),
    )


# What a run records beside check-contraction's local figure (metrics.json)
PER_UPDATE_NOTE = (
    "a run records the same 2-norm for every update, on the linearisations along that "
    "update's trial input, in metrics.json as local_contraction.norm_2"
)


@dataclass(frozen=True)
class LocalContraction:
    """The local eq. 47 of each update of a run: ``norm_2[k]`` is ||I - G_a,k G_n,k^-1||_2
    for update k (from trial k to k + 1), with ``G_n,k`` the nominal model linearised
    along the trajectory it predicts for trial k's input ``u_k`` (the G the update learns
    with) and ``G_a,k`` the actual plant's model linearised along its own trajectory under
    ``u_k`` (the trial just measured; an LTI model's G as it is), each from its x0.
    ``basis`` says what was linearised, or why a figure is None."""

    norm_2: list[float | None]
    basis: str


# rows up to which the per-update 2-norm comes from the full SVD (check-contraction's way)
EXACT_SVD_ROWS = 500


def _local_norm_2(G_actual: np.ndarray, G_nominal: np.ndarray, N: int, m: int) -> float | None:
    """||I - G_a G_n^-1||_2 with the exact zeros of a causal operator above the diagonal
    blocks (as :func:`_local_report`); None when it is not finite."""
    with np.errstate(all="ignore"):
        M = paper_operator(G_actual, G_nominal)
        blocks = M.reshape(N, m, N, m)
        blocks.transpose(0, 2, 1, 3)[np.triu_indices(N, 1)] = 0.0
        if not np.all(np.isfinite(M)):
            return None
        if M.shape[0] <= EXACT_SVD_ROWS:
            return float(np.linalg.norm(M, 2))
    # the largest singular value alone, by ARPACK from a fixed start (metrics.json stays a
    # function of the config): 0.7 s against 33 s for the full SVD at 2000 rows (measured)
    import scipy.sparse.linalg as spla

    start = np.ones(M.shape[0]) / np.sqrt(M.shape[0])
    sigma = spla.svds(M, k=1, tol=1e-12, v0=start, return_singular_vectors=False)
    return float(sigma[0])


def local_contraction(cfg: ExperimentConfig, inputs: np.ndarray) -> LocalContraction | None:
    """:class:`LocalContraction` of a run of ``cfg`` whose trial inputs are ``inputs``
    ``(K, N, ninputs)`` (every trial: the figure of update k needs ``u_k``); None when it
    does not apply: neither model is ``kind: ode``, or the law does not learn on the
    nominal model's G (model-free laws, closed-loop laws, static plans). On a linear
    ``kind: ode`` every figure is check-contraction's (the linearisations are the models).
    Without a plant model (a session on a machine) only the nominal model's linearisation
    is known, and eq. 47 needs both: the figures are None and ``basis`` says so."""
    from ilctrack.controllers import REGISTRY

    spec = REGISTRY[cfg.controller.kind]
    odes = [m for m in (cfg.plant, cfg.nominal) if m is not None and m.kind == "ode"]
    model_based = spec.doc.model_required.startswith("nominal model")
    if not odes or not spec.learning or spec.closed_loop or not model_based:
        return None
    updates = max(len(inputs) - 1, 0)
    experiment = build_experiment(cfg)
    problem, plant = experiment.problem, experiment.plant_model
    N, m, p = problem.N, problem.nominal.ninputs, problem.nominal.noutputs
    why = None
    if plant is None:
        why = (
            "not computed: no plant model (learning on a machine), so only the nominal "
            "model's linearisation is known and eq. 47 needs the plant's too"
        )
    elif m != p or not DenseLifted.fits(N, m, p):
        why = f"not computed: needs a square G within the dense size, got {N * p}x{N * m}"
    if why is not None:
        return LocalContraction([None] * updates, why)
    figures: list[float | None] = []
    for u in inputs[:updates]:
        try:
            G_nominal = problem.G_at(u).matrix
        except SolverFailure:  # the model escapes under this input
            figures.append(None)
            continue
        with np.errstate(all="ignore"):
            if isinstance(plant, DiscreteStateSpace):
                G_actual = plant.lifted(N)
            else:
                G_actual = plant.linearise(u, experiment.plant_x0).lifted()
        figures.append(_local_norm_2(G_actual, G_nominal, N, m))
    return LocalContraction(
        figures,
        "plant and nominal model linearised along each update's trial input (local: for "
        "small errors near that trajectory)",
    )


def check_contraction(cfg: ExperimentConfig) -> ContractionReport:
    """The verdict of the configured law's own iteration operator, with the figures of
    eq. 47 beside it (see :func:`require_computable` for what must hold first)."""
    experiment = build_experiment(cfg)
    if _nonlinear(experiment):
        return _local_report(cfg, experiment)
    problem, plant, spec = experiment.problem, experiment.plant_model, experiment.spec
    N = problem.N
    params = cfg.controller
    system, learner = "plant", None
    if spec.learns_on is not None:  # mpc_ilc: the closed loops under its MPC
        learned = spec.learns_on(params, problem, plant)
        plant, problem, spec, params = learned.actual, learned.problem, learned.spec, learned.params
        system, learner = "closed_loop", spec.kind
    context = {"law": cfg.controller.kind, "system": system, "learner": learner}
    if not problem.dense:
        # long trials: the same figures on the simulated operators (criterion docstring)
        actual = SimulatedLifted(plant, N)
        paper = OperatorNorms(operator_criterion(actual, SimulatedLifted(problem.nominal, N)))
        markov = None
    else:
        with np.errstate(all="ignore"):
            markov = (plant.markov_parameters(N), problem.nominal.markov_parameters(N))
        paper = OperatorNorms(paper_criterion(*markov))
    if not spec.learning:
        reason = (
            f"{spec.kind} does not learn: every trial runs the same controller, so there is "
            "no iteration from trial to trial to contract"
        )
        return ContractionReport(paper=paper, law_operator=None, not_applicable=reason, **context)
    if not spec.operator.inverts_nominal and spec.operator.learning_matrix is None:
        reason = spec.operator.none_because or f"{spec.kind} declares no linear learning matrix L"
        return ContractionReport(
            paper=paper, law_operator=None, not_applicable=f"{spec.kind}: {reason}", **context
        )
    found = _law_operator(spec, params, problem, plant, paper, markov)
    if system == "closed_loop":
        found["operator"] = found["operator"].replace("G_", "T_")
    if spec.operator.learning_filter is not None:
        frequency = _frequency(spec, params, problem, plant)
        if system == "closed_loop":  # the symbol of the closed loop T, not of the plant
            operator = frequency.operator.replace("P(e^jw)", "T(e^jw)")
            frequency = dataclasses.replace(frequency, operator=operator)
        found["frequency"] = frequency
    return ContractionReport(paper=paper, **found, **context)


def _frequency(spec, params, problem, plant) -> FrequencyCriterion:
    """The frequency criterion of a law with a time-invariant L, on the actual plant (or
    closed loop), with the loop's learning gain and Q-filter."""
    from ilctrack.core.filters import QFilter

    taps, lead = spec.operator.learning_filter(params, problem)
    q = getattr(params, "q_filter", None)
    q_gain = None
    if q is not None:
        q_gain = QFilter(q.cutoff_hz, q.order, problem.dt, q.padding).gain
    return frequency_criterion(
        plant.A,
        plant.B,
        plant.C,
        problem.dt,
        taps,
        lead,
        learning_gain=float(getattr(params, "learning_gain", 1.0)),
        q_gain=q_gain,
    )
