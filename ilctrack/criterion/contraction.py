"""The convergence criterion for model-based ILC (paper section 4.2, eq. 44-47).

With du_k = L e_k the error of the next trial is e_{k+1} = (I - G_actual L) e_k (eq. 44).
ILC-QP has L = G_nominal^{-1} (eq. 45-46), so the paper's criterion is
||I - G_actual G_nominal^{-1}|| < 1 (eq. 47). Any other law with a linear update
(its ``LawSpec.learning_matrix``: ILC-LQR's L = -K, ILC-PD's bidiagonal L) has its own
operator, reported too when it is the config's controller.

``mpc_ilc`` learns a feedforward on the closed loop under its MPC, so for it both G are
the lifted closed loops from the feedforward to the output (the actual plant and the
nominal model under the same MPC, :mod:`ilctrack.core.closed_loop`), and the law operator is
its learning law's ``I - T_actual L``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ilctrack.experiment.build import build_experiment
from ilctrack.config.experiment import ExperimentConfig
from ilctrack.core.collocation import initial_input
from ilctrack.core.operators import DenseLifted
from ilctrack.criterion.norms import (
    DEFAULT_TOLERANCE,
    EPS,
    CriterionFigures,
    Figure,
    operator_criterion,
    operator_figures,
    paper_criterion,
)
from ilctrack.core.models import DiscreteStateSpace
from ilctrack.core.numerics import check_invertible_lifted, finite_markov
from ilctrack.core.operators import SimulatedLifted
from ilctrack.core.solve import SolverFailure

GUARANTEES = {
    "norm_2": "below 1: ||e||_2 falls at every trial, by at least this factor (monotonic)",
    "norm_inf": "below 1: max |e| falls at every trial, by at least this factor (monotonic)",
    "spectral_radius": "below 1: e -> 0 as trials go on (asymptotic only; it may grow first); "
    "at or above 1: some error grows without bound",
}
# Exit codes of check-contraction: the criterion holds, fails, or cannot be stated.
GUARANTEED, NOT_GUARANTEED, NOT_COMPUTABLE = 0, 1, 3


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
class ContractionReport:
    paper: OperatorNorms  # I - G_actual G_nominal^{-1}, eq. 47
    law: str  # the controller the law operator belongs to
    law_operator: OperatorNorms | None  # I - G_actual L for the config's own law, if linear
    # what G is: "plant" (eq. 47 as printed), or "closed_loop" (mpc_ilc: G_actual and
    # G_nominal are the lifted closed loops under its MPC, from the feedforward to y), or
    # "linearisation" (a nonlinear plant or model: both linearised along trial 0, local)
    system: str = "plant"
    learner: str | None = None  # mpc_ilc: the learning law of its feedforward

    @property
    def guaranteed(self) -> bool:
        """Eq. 47 in the induced 2-norm: monotonic convergence of ||e||_2 for ILC-QP."""
        return self.paper.norm_2 is not None and self.paper.norm_2 < 1

    @property
    def exit_code(self) -> int:
        if self.paper.norm_2 is None:
            return NOT_COMPUTABLE
        return GUARANTEED if self.guaranteed else NOT_GUARANTEED

    def to_dict(self) -> dict:
        """Strict-JSON data: a figure that cannot be stated is null, with its status."""
        out = {
            **self.paper.to_dict(),
            "guaranteed": self.guaranteed,
            "computable": self.paper.norm_2 is not None,
            "condition_nominal": self.paper.figures.condition_nominal,
            "method": self.paper.figures.method,
            "law": self.law,
            "system": self.system,
        }
        if self.learner is not None:
            out["learner"] = self.learner
        if self.law_operator is not None:
            law = self.law_operator
            out["law_operator"] = {
                **law.to_dict(),
                "guaranteed": law.norm_2 is not None and law.norm_2 < 1,
            }
        out["meaning"] = GUARANTEES
        return out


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
            f"controller.kind: check-contraction of {cfg.controller.kind} learns on the closed "
            "loop under its MPC, which is not linearised for a nonlinear plant"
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
    return ContractionReport(
        paper=OperatorNorms(figures),
        law=cfg.controller.kind,
        law_operator=None,
        system="linearisation",
    )


def check_contraction(cfg: ExperimentConfig) -> ContractionReport:
    """The figures of eq. 47 for ``cfg`` (see :func:`require_invertible_nominal` for what
    must hold first), and of its law's own operator when the law is linear."""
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
    if not problem.dense:
        # long trials: the same figures on the simulated operators (criterion docstring);
        # a law's own operator needs its dense L and is not stated
        actual = SimulatedLifted(plant, N)
        paper = OperatorNorms(operator_criterion(actual, SimulatedLifted(problem.nominal, N)))
        return ContractionReport(
            paper=paper, law=cfg.controller.kind, law_operator=None, system=system, learner=learner
        )
    with np.errstate(all="ignore"):
        markov_actual = plant.markov_parameters(N)
        markov_nominal = problem.nominal.markov_parameters(N)
    paper = OperatorNorms(paper_criterion(markov_actual, markov_nominal))
    law_operator = None
    if spec.learning_matrix is not None:
        # the law the run uses, du = L e (for ILC-LQR, L = -K of eq. 32)
        try:
            L = spec.learning_matrix(params, problem)
        except SolverFailure as failure:  # the law's own gain cannot be computed
            failed = Figure.failed("solver_failed", str(failure))
            figures = CriterionFigures(failed, failed, failed, None, "the law's L")
        else:
            with np.errstate(all="ignore"):
                M = iteration_operator(plant.lifted(N), L)
            figures = operator_figures(M)
        law_operator = OperatorNorms(figures)
    return ContractionReport(
        paper=paper,
        law=cfg.controller.kind,
        law_operator=law_operator,
        system=system,
        learner=learner,
    )
