"""Numerical checks on a built problem, and weights as matrices.

The laws call these from their ``check`` (see :class:`ilctrack.controllers.base.LawSpec`)
and :mod:`ilctrack.experiment.build` when it discretises. Each raises
``ValueError("dotted.field: what is wrong")``, which the loader reports as one line.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from ilctrack.core.models import DiscreteStateSpace, StateSpace
from ilctrack.core.operators import DenseLifted

# C B_d with a larger condition number is treated as singular (G_nominal is then too).
MAX_CONDITION = 1e12


def shape(matrix: list[list[float]]) -> tuple[int, int]:
    """(rows, columns) of a list of rows; ValueError for a ragged or empty one."""
    rows = len(matrix)
    cols = {len(row) for row in matrix}
    if rows == 0 or cols == {0}:
        raise ValueError("must be a non-empty matrix (a list of rows)")
    if len(cols) > 1:
        raise ValueError(f"rows have different lengths {sorted(cols)}: a matrix needs equal rows")
    return rows, cols.pop()


def discretize(A, B, C, dt: float, field: str) -> DiscreteStateSpace:
    """The ZOH discretisation (paper eq. 11-12), refused when it does not fit in floats."""
    A, B, C = (np.asarray(M, dtype=float) for M in (A, B, C))
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        try:
            discrete = StateSpace(A=A, B=B, C=C).discretize(dt)
        except (ArithmeticError, ValueError, np.linalg.LinAlgError):
            discrete = None
    if discrete is None or not (np.isfinite(discrete.A).all() and np.isfinite(discrete.B).all()):
        scale_A, scale_B = (float(np.abs(M).max()) * dt for M in (A, B))
        raise ValueError(
            f"{field}.{'A' if scale_A >= scale_B else 'B'}: the zero-order-hold "
            f"discretisation at dt = {dt} overflows (|A dt| up to {scale_A:.3g}, |B dt| up to "
            f"{scale_B:.3g}: exp([A B; 0 0] dt) is not finite); scale the model or shorten dt"
        )
    return discrete


def finite_markov(model: DiscreteStateSpace, N: int, field: str) -> np.ndarray:
    """The Markov parameters C A^k B, k < N (the blocks of the lifted G, eq. 17)."""
    with np.errstate(all="ignore"):
        markov = model.markov_parameters(N)
    if not np.isfinite(markov).all():
        k = int(np.argmax(~np.isfinite(markov).reshape(N, -1).all(axis=1)))
        raise ValueError(
            f"{field}.A: the lifted model G overflows: C A^k B is not a finite number "
            f"from k = {k} on (N = {N}); shorten the trial or scale the model"
        )
    return markov


# What check_invertible_lifted cannot promise; laws that invert G_nominal show it in validate.
INVERSE_NOT_CHECKED = (
    "validate checks that C B_d, the first Markov parameter, is invertible, not how well "
    "conditioned G_nominal is over the whole trial (a sampled zero outside the unit circle "
    "makes it ill-conditioned): check-contraction and the run report that"
)


def check_invertible_lifted(
    model: DiscreteStateSpace, N: int, law: str, *, square: bool, field: str = "controller.kind"
) -> None:
    """What a law built on G_nominal (eq. 17) needs: G fits, is finite and has full row rank
    (``square``: is invertible). G is block lower triangular with C B_d on its diagonal,
    so its rank is decided by C B_d, the first Markov parameter.

    This checks C B_d only: G may still be too ill-conditioned to invert accurately
    (a sampled zero outside the unit circle makes cond(G) grow geometrically with N)."""
    m, p = model.ninputs, model.noutputs
    if square and m != p:
        raise ValueError(
            f"{field}: {law} needs G_nominal square, ninputs = noutputs, "
            f"got {m} inputs and {p} outputs"
        )
    if m < p:
        raise ValueError(
            f"{field}: {law} solves G_nominal du = e, which needs ninputs >= noutputs, "
            f"got {m} inputs and {p} outputs"
        )
    DenseLifted.check_size(N, m, p, law)
    markov = finite_markov(model, N, "nominal")
    check_first_markov(markov[0], model.dt, law)


def check_first_markov(D: np.ndarray, dt: float, law: str) -> None:
    """C B_d must be invertible (square) or of full row rank, to a condition number of
    MAX_CONDITION."""
    p, m = D.shape
    sigma = np.linalg.svd(D, compute_uv=False)
    if sigma[0] > 0 and sigma[-1] > sigma[0] / MAX_CONDITION:
        return
    condition = sigma[0] / sigma[-1] if sigma[-1] > 0 else math.inf
    weak = [i for i in range(p) if not np.any(np.abs(D[i]) > sigma[0] / MAX_CONDITION)]
    if sigma[0] == 0:
        where, why = "nominal.B", "no output responds to any input within one step (C B_d = 0)"
    elif weak:
        where = "nominal.C"
        why = (
            f"output {weak[0]} (row {weak[0]} of C) responds to the inputs within one step "
            f"not at all or {MAX_CONDITION:.0e} times less than the others: an output the "
            f"inputs cannot reach, or a relative degree too high for dt = {dt}"
        )
    else:
        where = "nominal.B"
        why = "the inputs move the outputs along fewer than noutputs directions"
    need = "invertible" if m == p else f"of full row rank ({p})"
    raise ValueError(
        f"{where}: C B_d, the nominal model's first Markov parameter at dt = {dt}, is "
        f"singular ({p}x{m}, condition number {condition:.3g}): {why}; {law} needs it {need}"
    )


def _eigenvalues(W: np.ndarray) -> np.ndarray:
    """Eigenvalues of a symmetric W relative to its largest entry (no overflow near 1e308)."""
    scale = float(np.abs(W).max())
    return np.linalg.eigvalsh(W / scale) if scale > 0 else np.zeros(len(W))


def positive_definite(weight: float | list[list[float]]) -> bool:
    if isinstance(weight, float | int):
        return weight > 0
    return bool(_eigenvalues(np.asarray(weight, dtype=float)).min() > 1e-12)


def check_weight(weight: float | list[list[float]], sizes: tuple[int, ...], field: str) -> None:
    """A scalar >= 0, or a symmetric PSD matrix of one of ``sizes``."""
    if isinstance(weight, float | int):
        if weight < 0:
            raise ValueError(f"{field}: must be >= 0, got {weight}")
        return
    try:
        rows, cols = shape(weight)
    except ValueError as exc:
        raise ValueError(f"{field}: {exc}") from None
    if rows != cols or rows not in sizes:
        want = " or ".join(f"{s}x{s}" for s in sizes)
        raise ValueError(f"{field}: must be a scalar or {want}, got {rows}x{cols}")
    W = np.asarray(weight, dtype=float)
    if not np.allclose(W, W.T, atol=1e-12):
        raise ValueError(f"{field}: must be symmetric")
    if _eigenvalues(W).min() < -1e-10:
        raise ValueError(f"{field}: must be positive semidefinite")


def weight_matrix(weight: float | list[list[float]], block: int, repeat: int = 1) -> np.ndarray:
    """A weight as a matrix: ``s`` -> ``s I``; a ``block x block`` matrix repeated
    ``repeat`` times on the diagonal; a full lifted matrix as given."""
    size = block * repeat
    if isinstance(weight, float | int):
        return float(weight) * np.eye(size)
    W = np.asarray(weight, dtype=float)
    if W.shape[0] == size:
        return W
    return np.kron(np.eye(repeat), W)
