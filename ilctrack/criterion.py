"""Figures of the ILC contraction criterion that are never a silently wrong number.

The paper's criterion (section 4.2) is ``||M|| < 1`` for the iteration operator

    M = I - G_actual G_nominal^{-1}                      (paper eq. 46-47)

of ``e_{k+1} = M e_k``. Both ``G`` are the lifted block lower-triangular Toeplitz
matrices of eq. 17, built from the Markov parameters ``C A^k B``. So is ``M``: it is the
lifted matrix of the series system ``(P_nominal - P_actual) P_nominal^{-1}``, and this module
works on Markov parameters (sequences of ``p x m`` blocks, shape ``(N, p, m)``) rather than
on explicit inverses:

1. the Markov parameters ``g`` of ``G_nominal^{-1}`` by block forward substitution,
   ``g_0 = D^{-1}``, ``g_k = -D^{-1} sum_{j=1..k} h_j g_{k-j}`` with ``D = C B_d``;
2. the Markov parameters of ``M`` as the convolution ``m = (h_nominal - h_actual) * g``;
3. ``||M||_inf`` from the last block row (it holds every lag, so its row sums are the
   largest), ``||M||_2`` from the singular values of the lifted ``M``, and the spectral
   radius from the diagonal block ``m_0 = I - D_actual D_nominal^{-1}``: ``M`` is block
   lower triangular with every diagonal block ``m_0``.

Every figure comes with a first-order bound on its error that covers both the rounding
of the data (each Markov parameter is taken to carry a relative error of ``N p eps``, the
size of the rounding of ``C A^k B`` itself) and the rounding of steps 1-3. Both scale
with ``cond(G_nominal)``, and no algorithm can do better on these data: a perturbation of
``G_actual`` by ``eps ||G||`` moves ``M`` by up to ``eps cond(G_nominal)``. (A stacked QR
of ``[G_n - G_a; G_n]`` avoids forming the inverse, but the sensitivity of the figure to
its data is the same, so it does not make more figures computable; the forward
substitution is backward stable componentwise, which the bound uses.) A figure whose
bound exceeds the tolerance is returned as a status with the condition estimate, never
as a number. Example: the sampled 2-D triple integrator at ``dt = 0.1``, ``N = 100`` has
a sampling zero at -3.73, ``cond(G_nominal) ~ 5e21``, and the exact ``||M||_inf`` of its
float Markov parameters (computed in rational arithmetic) is ``3.8e41``, although the
models are exactly proportional: the figure ``0.2`` is not in the data.

Accuracy convention: ``Figure.accuracy`` bounds ``|value - exact| / max(value, 1)``,
i.e. it is relative for figures of 1 or more and absolute below 1, the scale on which
a contraction criterion is read.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

EPS = float(np.finfo(float).eps)
DEFAULT_TOLERANCE = 1e-5  # accuracy a figure must reach to be returned as a number


@dataclass(frozen=True)
class Figure:
    """One figure of an iteration operator, or why it cannot be given.

    ``status`` is ``"ok"`` (``value`` finite, ``|value - exact| <= accuracy *
    max(value, 1)`` to first order), ``"ill_conditioned"`` (the attainable accuracy is
    worse than the tolerance), ``"not_invertible"`` (``G_nominal`` is singular to working
    precision), ``"overflow"`` (non-finite data or a result beyond the float range),
    ``"not_square"`` (``ninputs != noutputs``, so ``G_nominal`` has no inverse) or
    ``"not_converged"`` (LAPACK's SVD or eigensolver failed on finite data).
    """

    value: float | None  # None unless status == "ok"; always finite when present
    status: str
    accuracy: float | None  # error bound of value relative to max(value, 1), when ok
    reason: str = ""  # one line when status != "ok"

    @classmethod
    def failed(cls, status: str, reason: str) -> Figure:
        return cls(value=None, status=status, accuracy=None, reason=reason)

    @classmethod
    def bounded(
        cls, value: float, error: float, tolerance: float, condition: str, what: str
    ) -> Figure:
        """``value`` with absolute error bound ``error``, or ill_conditioned if too large."""
        if not (np.isfinite(value) and np.isfinite(error)):
            return cls.failed("overflow", f"{what} is beyond the float range ({condition})")
        accuracy = error / max(value, 1.0)
        if accuracy > tolerance:
            return cls.failed(
                "ill_conditioned",
                f"{what}: attainable accuracy {accuracy:.1e} exceeds {tolerance:.0e} ({condition})",
            )
        return cls(value=float(value), status="ok", accuracy=float(max(accuracy, EPS)))


@dataclass(frozen=True)
class CriterionFigures:
    """The three figures of ``e_{k+1} = M e_k`` (paper eq. 47) and how they were found."""

    norm_2: Figure  # induced 2-norm: below 1, ||e||_2 falls at every trial
    norm_inf: Figure  # induced inf-norm: below 1, max |e| falls at every trial
    spectral_radius: Figure  # below 1, e -> 0 (asymptotically only)
    condition_nominal: float | None  # estimate of cond_2(G_nominal); None if it overflowed
    method: str  # one line: how the figures were computed


def _all_failed(status: str, reason: str, method: str, condition=None) -> CriterionFigures:
    fig = Figure.failed(status, reason)
    return CriterionFigures(fig, fig, fig, condition, method)


def _lifted(markov: np.ndarray) -> np.ndarray:
    """Block lower-triangular Toeplitz matrix ``(N p, N m)`` of ``markov`` ``(N, p, m)``.

    Block ``(i, j)`` is ``markov[i - j]`` for ``i >= j`` (paper eq. 17, time-major).
    """
    N, p, m = markov.shape
    lag = np.arange(N)[:, None] - np.arange(N)[None, :]
    blocks = markov[np.clip(lag, 0, None)] * (lag >= 0)[:, :, None, None]
    return blocks.transpose(0, 2, 1, 3).reshape(N * p, N * m)


def _norm_2(X: np.ndarray) -> float:
    """Largest singular value of a dense matrix; raises LinAlgError if LAPACK fails.

    From the largest eigenvalue of the Gram matrix ``X^T X`` (of ``X`` scaled by a power of
    two, so that it neither over- nor underflows): Weyl's theorem bounds its error by
    ``n eps ||X||^2``, i.e. ``n eps / 2`` relative in ``||X||_2``, the same order as a
    dense SVD, at a quarter of the cost (measured: 0.8 s against 3.3 s at n = 1000).
    """
    if X.size == 0 or not np.any(X):
        return 0.0
    exponent = _scale_exponent(X)
    Y = np.ldexp(X, -exponent)
    gram = Y.T @ Y if Y.shape[0] >= Y.shape[1] else Y @ Y.T
    n = gram.shape[0]
    try:
        top = scipy.linalg.eigh(
            gram, eigvals_only=True, subset_by_index=[n - 1, n - 1], check_finite=False
        )[0]
    except np.linalg.LinAlgError:
        top = scipy.linalg.svdvals(Y, check_finite=False)[0] ** 2
    return float(np.ldexp(np.sqrt(max(top, 0.0)), exponent))


def _norm_2_estimate(X: np.ndarray, steps: int = 100) -> float:
    """A lower estimate of ``||X||_2`` by power iteration on ``X^T X`` (O(steps n^2)).

    Used only for the reported ``cond(G_nominal)`` (measured within 2% of the dense
    SVD's on random plants); error bounds use upper bounds instead.
    """
    v = np.cos(np.arange(X.shape[1]) + 1.0)  # deterministic, not orthogonal to much
    estimate = 0.0
    for _ in range(steps):
        v = v / np.linalg.norm(v)
        w = X @ v
        estimate = float(np.linalg.norm(w))
        if estimate == 0.0:
            return 0.0
        v = X.T @ w
    return estimate


def _toeplitz_norm_2_bound(markov: np.ndarray) -> float:
    """Upper bound of ``||T(markov)||_2`` (and of ``|| |T| ||_2``): ``sqrt(||T||_1 ||T||_inf)``."""
    return float(np.sqrt(_toeplitz_norm_1(markov) * _toeplitz_norm_inf(markov)))


def _toeplitz_norm_inf(markov: np.ndarray) -> float:
    """``||T(markov)||_inf`` of the lifted matrix, from its last block row: ``(N, p, m)``."""
    return float(np.abs(markov).sum(axis=(0, 2)).max())


def _toeplitz_norm_1(markov: np.ndarray) -> float:
    """``||T(markov)||_1`` of the lifted matrix, from its first block column."""
    return float(np.abs(markov).sum(axis=(0, 1)).max())


def _inverse_markov(markov: np.ndarray) -> np.ndarray | None:
    """Markov parameters ``(N, m, p)`` of ``T(markov)^{-1}`` for ``markov`` ``(N, p, m)``.

    Block forward substitution on ``T(h) T(g) = I``: ``g_0 = h_0^{-1}``,
    ``g_k = -h_0^{-1} sum_{j=1..k} h_j g_{k-j}``. None if it overflows (then
    ``cond(G) > 1e300`` or so, since the caller scales ``max |h| = 1``).
    """
    N, p, _ = markov.shape
    # D is small and its condition was checked by the caller; one explicit inverse keeps
    # the loop free of per-step LAPACK calls (whose overhead dominates for p x p blocks)
    D_inv = np.linalg.inv(markov[0])
    g = np.empty((N, p, p))
    g[0] = D_inv
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(1, N):
            acc = np.einsum("jab,jbc->ac", markov[1 : k + 1], g[k - 1 :: -1])
            g[k] = -D_inv @ acc
            if not np.all(np.isfinite(g[k])):
                return None
    return g


def _eigen_error(T: np.ndarray, perturbation: float) -> tuple[float, float]:
    """Spectral radius of a small or dense square ``T`` and a bound on its error.

    ``perturbation`` bounds ``||delta T||_2``. The bound is the smaller of the first-order
    eigenvalue bound ``perturbation / min_i s_i`` (``s_i = |y_i^H x_i|`` with unit left and
    right eigenvectors; infinite when T is numerically defective) and Elsner's theorem
    ``(2 ||T|| + perturbation)^(1 - 1/n) perturbation^(1/n)``, which holds for any matrix.
    Raises LinAlgError if LAPACK fails.
    """
    n = T.shape[0]
    w, vl, vr = scipy.linalg.eig(T, left=True, right=True, check_finite=False)
    rho = float(np.max(np.abs(w)))
    vl = vl / np.linalg.norm(vl, axis=0)
    vr = vr / np.linalg.norm(vr, axis=0)
    s = np.abs(np.sum(vl.conj() * vr, axis=0))
    first_order = perturbation / s.min() if s.min() > 0 else np.inf
    norm_T = _norm_2(T)
    elsner = (2 * norm_T + perturbation) ** (1 - 1 / n) * perturbation ** (1 / n)
    return rho, float(min(first_order, elsner))


def _scale_exponent(X: np.ndarray) -> int:
    """``e`` with ``2^(e-1) <= max |X| < 2^e``; scaling by ``2^-e`` is exact."""
    return int(np.frexp(np.max(np.abs(X)))[1])


def paper_criterion(
    markov_actual: np.ndarray,
    markov_nominal: np.ndarray,
    *,
    tolerance: float = DEFAULT_TOLERANCE,
) -> CriterionFigures:
    """Figures of ``M = I - G_actual G_nominal^{-1}`` (paper eq. 46-47).

    ``markov_actual`` and ``markov_nominal`` are the Markov parameters ``C A^k B``,
    ``k = 0 ... N-1``, of the actual plant and the nominal model, each ``(N, p, m)``
    (``p`` outputs, ``m`` inputs); ``M`` is ``(N p, N p)``. A figure whose error bound
    (see the module docstring) exceeds ``tolerance`` relative to ``max(value, 1)`` is
    returned as ``ill_conditioned``. Never raises for bad numbers; never returns a
    non-finite value. Raises ValueError only if the two arrays do not have one shape
    ``(N, p, m)``. Cost: O(N^2 p^3) for the sequences and three dense SVDs of size N p.
    """
    h_a = np.asarray(markov_actual, dtype=float)
    h_n = np.asarray(markov_nominal, dtype=float)
    if h_a.ndim != 3 or h_a.shape != h_n.shape or h_a.shape[0] == 0:
        raise ValueError(
            "markov_actual and markov_nominal must both be (N, noutputs, ninputs) with N >= 1, "
            f"got {h_a.shape} and {h_n.shape}"
        )
    N, p, m = h_n.shape
    method = (
        "inverse Markov sequence of the nominal by block forward substitution, "
        "M's Markov parameters by convolution (eq. 46), norms of the lifted M (eq. 47); "
        "error bounds from cond(G_nominal)"
    )
    if p != m:
        return _all_failed(
            "not_square", f"G_nominal is {N * p}x{N * m} (p={p}, m={m}): no inverse", method
        )
    if not (np.all(np.isfinite(h_a)) and np.all(np.isfinite(h_n))):
        return _all_failed("overflow", "the Markov parameters are not all finite", method)
    if not np.any(h_n[0]):
        return _all_failed(
            "not_invertible", "D_nominal = C B_d is zero, so G_nominal is singular", method
        )
    # M is unchanged when both plants are scaled alike; a power of two keeps every digit
    # and brings gains of 1e-300 or 1e100 to O(1), where LAPACK converges.
    exponent = _scale_exponent(h_n)
    with np.errstate(over="ignore"):
        h_n, h_a = np.ldexp(h_n, -exponent), np.ldexp(h_a, -exponent)
    if not np.all(np.isfinite(h_a)):
        return _all_failed(
            "overflow", "actual/nominal gain ratio is beyond the float range", method
        )
    u = N * p * EPS  # relative error carried by the data and by each summation

    try:
        D_n, D_a = h_n[0], h_a[0]
        cond_D = float(np.linalg.cond(D_n))
        if not np.isfinite(cond_D) or cond_D * EPS >= 1:
            return _all_failed(
                "not_invertible",
                f"D_nominal = C B_d is singular to working precision (cond {cond_D:.1e})",
                method,
            )
        spectral_radius = _paper_spectral_radius(D_a, D_n, cond_D, u, tolerance)
        norm_2, norm_inf, condition = _paper_norms(h_a, h_n, u, tolerance)
    except np.linalg.LinAlgError as error:
        return _all_failed("not_converged", f"LAPACK failed: {error}", method)
    return CriterionFigures(norm_2, norm_inf, spectral_radius, condition, method)


def _paper_spectral_radius(
    D_a: np.ndarray, D_n: np.ndarray, cond_D: float, u: float, tolerance: float
) -> Figure:
    """Spectral radius of ``M`` = that of its diagonal block ``m_0 = I - D_a D_n^{-1}``.

    ``D_a``, ``D_n`` are ``(p, p)``. The bound on ``||delta m_0||`` is the first-order
    perturbation of ``(D_n - D_a) D_n^{-1}`` under relative errors ``u`` of both D, which
    the solve's backward error is also within.
    """
    m_0 = scipy.linalg.solve(D_n.T, (D_n - D_a).T, check_finite=False).T
    norm_m0 = _norm_2(m_0)
    # delta m_0 = (-dD_a + (I - m_0) dD_n) D_n^{-1}, and ||D_a|| <= ||I - m_0|| ||D_n||
    perturbation = 2 * u * (1 + norm_m0) * cond_D * 2 + EPS * norm_m0
    rho, error = _eigen_error(m_0, perturbation)
    return Figure.bounded(rho, error, tolerance, f"cond(D_nominal) {cond_D:.1e}", "rho(M)")


def _paper_norms(
    h_a: np.ndarray, h_n: np.ndarray, u: float, tolerance: float
) -> tuple[Figure, Figure, float | None]:
    """``||M||_2`` and ``||M||_inf`` from scaled Markov parameters ``(N, p, p)``."""
    g = _inverse_markov(h_n)
    if g is None:
        reason = "the Markov parameters of G_nominal^{-1} overflow: cond(G_nominal) > 1e300"
        fig = Figure.failed("ill_conditioned", reason)
        return fig, fig, None
    with np.errstate(over="ignore", invalid="ignore"):
        condition = _norm_2_estimate(_lifted(h_n)) * _norm_2_estimate(_lifted(g))
        cond_bound = _toeplitz_norm_2_bound(h_n) * _toeplitz_norm_2_bound(g)
    cond_text = f"cond(G_nominal) {condition:.1e}"
    if not (np.isfinite(condition) and np.isfinite(cond_bound)):
        fig = Figure.failed("ill_conditioned", "cond(G_nominal) overflows the float range")
        return fig, fig, None
    if u * cond_bound >= 0.5:  # the first-order bounds below no longer hold
        fig = Figure.failed(
            "ill_conditioned",
            f"{cond_text}: the data's rounding ({u:.0e}) alone can change M by O(1)",
        )
        return fig, fig, condition
    delta = h_n - h_a
    # paper eq. 46: the first block column of M = T(h_n - h_a) T(g) holds M's Markov
    # parameters m_k = sum_j delta_j g_{k-j}
    with np.errstate(over="ignore", invalid="ignore"):
        markov_M = (_lifted(delta) @ g.reshape(-1, g.shape[2])).reshape(g.shape)
    if not np.all(np.isfinite(markov_M)):
        fig = Figure.failed("overflow", f"the Markov parameters of M overflow ({cond_text})")
        return fig, fig, condition

    norm_inf = _toeplitz_norm_inf(markov_M)
    cond_inf = _toeplitz_norm_inf(h_n) * _toeplitz_norm_inf(g)
    # data: delta M = (-dG_a + (I - M) dG_n) G_n^{-1} with ||G_a|| <= ||I - M|| ||G_n||,
    # both of relative size u (the forward substitution's backward error is within it);
    # the convolution errs by u |T(delta)| |T(g)|; forming the norm by u ||M||.
    conv_inf = _toeplitz_norm_inf(np.abs(delta)) * _toeplitz_norm_inf(np.abs(g))
    error_inf = 4 * u * (1 + norm_inf) * cond_inf + u * conv_inf + u * norm_inf
    fig_inf = Figure.bounded(
        norm_inf, error_inf, tolerance, f"cond_inf(G_nominal) {cond_inf:.1e}", "||M||_inf"
    )

    norm_2 = _norm_2(_lifted(markov_M))
    conv_2 = _toeplitz_norm_2_bound(delta) * _toeplitz_norm_2_bound(g)
    error_2 = 4 * u * (1 + norm_2) * cond_bound + u * conv_2 + u * norm_2
    fig_2 = Figure.bounded(norm_2, error_2, tolerance, cond_text, "||M||_2")
    return fig_2, fig_inf, condition


def operator_figures(M: np.ndarray, *, tolerance: float = DEFAULT_TOLERANCE) -> CriterionFigures:
    """The three figures of an explicit iteration operator ``M`` ``(n, n)``, e.g. ``I - G_a L``.

    ``M`` is taken as exact: the error bounds cover only the rounding of this computation.
    ``||M||_2`` (backward-stable SVD, error ``n eps ||M||``) and ``||M||_inf`` (row sums,
    error ``n eps ||M||_inf``) are then always accurate. The spectral radius comes from
    ``scipy.linalg.eig`` with the bound ``n eps ||M|| / min_i s_i`` (``s_i`` the eigenvalue
    condition numbers), or Elsner's ``(2||M||)^(1-1/n) (n eps ||M||)^(1/n)`` if smaller:
    for a defective or nearly defective ``M`` (e.g. the block lower-triangular
    ``I - G_a G_n^{-1}``, one eigenvalue N times over, where eigvals errs by O(1)) this
    exceeds the tolerance and the figure is ``ill_conditioned``; use
    :func:`paper_criterion` there. An exactly lower-triangular ``M`` is read off its
    diagonal instead (exact). ``condition_nominal`` is None: there is no nominal model.
    """
    M = np.asarray(M, dtype=float)
    method = "dense SVD, row sums and eigenvalues of the explicit operator M"
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        return _all_failed("not_square", f"M must be square, got shape {M.shape}", method)
    if not np.all(np.isfinite(M)):
        return _all_failed("overflow", "M has non-finite entries", method)
    n = M.shape[0]
    if n == 0 or not np.any(M):
        zero = Figure(value=0.0, status="ok", accuracy=EPS)
        return CriterionFigures(zero, zero, zero, None, method)
    # a power of two is exact and keeps LAPACK away from under- and overflow; figures and
    # their error bounds are scaled back before they are judged
    exponent = _scale_exponent(M)
    X = np.ldexp(M, -exponent)
    u = n * EPS

    def judged(value: float, error: float, condition: str, what: str) -> Figure:
        with np.errstate(over="ignore"):
            value, error = np.ldexp(value, exponent), np.ldexp(error, exponent)
        return Figure.bounded(float(value), float(error), tolerance, condition, what)

    norm_inf = float(np.abs(X).sum(axis=1).max())
    fig_inf = judged(norm_inf, u * norm_inf, "row sums", "||M||_inf")
    try:
        norm_2 = _norm_2(X)
        fig_2 = judged(norm_2, u * norm_2, "dense SVD", "||M||_2")
    except np.linalg.LinAlgError as error:
        norm_2 = np.sqrt(n) * norm_inf  # an upper bound, for the eigenvalue bound below
        fig_2 = Figure.failed("not_converged", f"SVD of M did not converge: {error}")
    if not np.any(np.triu(X, 1)):
        rho = float(np.abs(np.diag(X)).max())
        fig_rho = judged(rho, EPS * rho, "lower triangular: the diagonal", "rho(M)")
    else:
        try:
            rho, error = _eigen_error(X, u * norm_2)
            fig_rho = judged(rho, error, "eigenvalue condition of M", "rho(M)")
        except np.linalg.LinAlgError as error:
            fig_rho = Figure.failed("not_converged", f"eigenvalues of M did not converge: {error}")
    return CriterionFigures(fig_2, fig_inf, fig_rho, None, method)
