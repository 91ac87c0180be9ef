"""The convergence criterion for model-based ILC (paper section 4.2, eq. 44-47).

With du_k = L e_k the error of the next trial is e_{k+1} = (I - G_actual L) e_k (eq. 44).
ILC-QP has L = G_nominal^{-1} (eq. 45-46), so the paper's criterion is
||I - G_actual G_nominal^{-1}|| < 1 (eq. 47). Any other law with a linear update
(its ``LawSpec.learning_matrix``: ILC-LQR's L = -K, ILC-PD's bidiagonal L) has its own
operator, reported too when it is the config's controller.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ilctrack.build import build_experiment
from ilctrack.config import ExperimentConfig
from ilctrack.numerics import check_invertible_lifted, finite_markov

GUARANTEES = {
    "norm_2": "below 1: ||e||_2 falls at every trial, by at least this factor (monotonic)",
    "norm_inf": "below 1: max |e| falls at every trial, by at least this factor (monotonic)",
    "spectral_radius": "below 1: e -> 0 as trials go on (asymptotic only; it may grow first); "
    "at or above 1: some error grows without bound",
}


@dataclass(frozen=True)
class OperatorNorms:
    """Norms of an iteration operator M, e_{k+1} = M e_k."""

    norm_2: float  # induced 2-norm, the largest singular value
    norm_inf: float  # induced inf-norm, the largest absolute row sum
    spectral_radius: float  # the largest |eigenvalue|

    @classmethod
    def of(cls, M: np.ndarray, spectral_radius: float | None = None) -> OperatorNorms:
        """Norms of M; pass ``spectral_radius`` when it is known from M's structure."""
        if spectral_radius is None:
            spectral_radius = float(np.max(np.abs(np.linalg.eigvals(M))))
        return cls(
            norm_2=float(np.linalg.norm(M, 2)),
            norm_inf=float(np.linalg.norm(M, np.inf)),
            spectral_radius=spectral_radius,
        )


@dataclass(frozen=True)
class ContractionReport:
    paper: OperatorNorms  # I - G_actual G_nominal^{-1}, eq. 47
    law: str  # the controller the law operator belongs to
    law_operator: OperatorNorms | None  # I - G_actual L for the config's own law, if linear

    @property
    def guaranteed(self) -> bool:
        """Eq. 47 in the induced 2-norm: monotonic convergence of ||e||_2 for ILC-QP."""
        return self.paper.norm_2 < 1

    def to_dict(self) -> dict:
        out = {**asdict(self.paper), "guaranteed": self.guaranteed, "law": self.law}
        if self.law_operator is not None:
            out["law_operator"] = {
                **asdict(self.law_operator),
                "guaranteed": self.law_operator.norm_2 < 1,
            }
        out["meaning"] = GUARANTEES
        return out


def iteration_operator(G_actual: np.ndarray, L: np.ndarray) -> np.ndarray:
    """M = I - G_actual L, so that e_{k+1} = M e_k for du_k = L e_k (eq. 44)."""
    return np.eye(G_actual.shape[0]) - G_actual @ L


def paper_operator(G_actual: np.ndarray, G_nominal: np.ndarray) -> np.ndarray:
    """I - G_actual G_nominal^{-1} (eq. 46), without forming the inverse."""
    # G_a G_n^{-1} = (G_n^{-T} G_a^T)^T
    return np.eye(G_actual.shape[0]) - np.linalg.solve(G_nominal.T, G_actual.T).T


def paper_spectral_radius(D_actual: np.ndarray, D_nominal: np.ndarray) -> float:
    """Spectral radius of I - G_actual G_nominal^{-1} from its structure.

    Both G are block lower triangular Toeplitz, so the operator is block lower triangular
    with every diagonal block I - D_a D_n^{-1} (D = C B_d, the first Markov parameter),
    and its eigenvalues are that block's, each N times over. np.linalg.eigvals on the
    lifted matrix cannot be used: an eigenvalue of multiplicity N in a non-normal matrix
    is perturbed by ~eps^(1/N), which is of order one (measured: 25.3 for a true 15.5).
    """
    block = np.eye(D_actual.shape[0]) - np.linalg.solve(D_nominal.T, D_actual.T).T
    return float(np.max(np.abs(np.linalg.eigvals(block))))


def require_invertible_nominal(cfg: ExperimentConfig) -> None:
    """Refuse a config whose G_nominal cannot be inverted, for the criterion of eq. 47.

    Raises ValueError("dotted.field: problem"), like validation, when ninputs != noutputs,
    when C B_d of the nominal model is singular, when a lifted G would not fit in memory
    or when G_actual or G_nominal overflows.
    """
    experiment = build_experiment(cfg)
    problem = experiment.problem
    check_invertible_lifted(
        problem.nominal, problem.N, "check-contraction", square=True, field="nominal.B"
    )
    finite_markov(experiment.plant_model, problem.N, "plant")


def check_contraction(cfg: ExperimentConfig) -> ContractionReport:
    experiment = build_experiment(cfg)
    problem = experiment.problem
    nominal = problem.nominal
    G_actual = experiment.plant_model.lifted(problem.N)
    G_nominal = problem.G.matrix
    paper = OperatorNorms.of(
        paper_operator(G_actual, G_nominal),
        spectral_radius=paper_spectral_radius(
            G_actual[: nominal.noutputs, : nominal.ninputs],
            G_nominal[: nominal.noutputs, : nominal.ninputs],
        ),
    )
    params = cfg.controller
    law_operator = None
    if experiment.spec.learning_matrix is not None:
        # the law the run uses, du = L e (for ILC-LQR, L = -K of eq. 32)
        L = experiment.spec.learning_matrix(params, problem)
        law_operator = OperatorNorms.of(iteration_operator(G_actual, L))
    return ContractionReport(paper=paper, law=params.kind, law_operator=law_operator)
