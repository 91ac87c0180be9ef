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

How accurate the norms can be is a property of the data, not of the algorithm: a
perturbation of the Markov parameters by ``eps ||G||`` (their own rounding) moves ``M`` by
up to ``eps cond(G_nominal) (1 + ||M||)``, since ``dM = (-dG_a + (I - M) dG_n) G_n^{-1}``.
(A stacked QR of ``[G_n - G_a; G_n]`` avoids forming the inverse, but the figure's
sensitivity to its data is the same, so it makes no more figures computable. The
forward substitution is backward stable componentwise, so it adds no more than the
data's own rounding.) Hence the accuracy stated with the norms is measured a posteriori:
the computation is repeated on the data moved by their rounding (each entry
independently by up to ``sqrt(N p) eps max|h|``), twice, and four times the largest
change of ``M`` is stated, plus ``N p eps`` for the last step. That is an estimate, not
a worst-case bound: the first-order worst case (``N p eps cond(G_nominal)``) overstates
the errors measured on the paper's plant by 10^4 and more, and serves only as a cut-off
(``eps cond >= 0.1``: nothing is computable). A figure whose stated accuracy exceeds the
tolerance is returned as ``ill_conditioned`` with the condition estimate, never as a
number. Example: the sampled 2-D triple integrator at ``dt = 0.1``, ``N = 100`` has a
sampling zero at -3.73, so ``G_nominal^{-1}`` grows like ``3.73^k`` and
``cond(G_nominal) = 5.5e62`` (a dense SVD reports ~5e21: its ``sigma_min`` is rounding
noise). The exact ``||M||_inf`` of its float Markov parameters, in rational arithmetic,
is ``3.8e41`` although the models are exactly proportional: ``0.2`` is not in the data.

The spectral radius needs only ``D = C B_d`` and is bounded a priori (first-order
perturbation of ``m_0`` under relative errors ``N p eps`` of both ``D``, then the
eigenvalue bounds of :func:`_eigen_error`).

Accuracy convention: ``Figure.accuracy`` estimates ``|value - exact| / max(value, 1)``,
i.e. relative for figures of 1 or more and absolute below 1, the scale on which a
contraction criterion is read.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EPS = float(np.finfo(float).eps)
DEFAULT_TOLERANCE = 1e-4  # stated accuracy a figure must reach to be returned as a number


@dataclass(frozen=True)
class Figure:
    """One figure of an iteration operator, or why it cannot be given.

    ``status`` is ``"ok"`` (``value`` finite, ``|value - exact| <= accuracy *
    max(value, 1)`` as estimated, see the module docstring), ``"ill_conditioned"`` (the
    attainable accuracy is worse than the tolerance), ``"not_invertible"``
    (``G_nominal`` is singular to working precision), ``"overflow"`` (non-finite data or
    a result beyond the float range),
    ``"not_square"`` (``ninputs != noutputs``, so ``G_nominal`` has no inverse) or
    ``"not_converged"`` (LAPACK's SVD or eigensolver failed on finite data).
    """

    value: float | None  # None unless status == "ok"; always finite when present
    status: str
    accuracy: float | None  # error of value relative to max(value, 1), when ok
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


def _singular(cond_D: float) -> bool:
    """D_nominal = C B_d singular to working precision (its condition number)."""
    return not np.isfinite(cond_D) or cond_D * EPS >= 1


def _not_invertible(cond_D: float, method: str) -> CriterionFigures:
    return _all_failed(
        "not_invertible",
        f"D_nominal = C B_d is singular to working precision (cond {cond_D:.1e})",
        method,
    )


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
    import scipy.linalg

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


def _toeplitz_matvec(markov: np.ndarray, v: np.ndarray, transpose: bool = False) -> np.ndarray:
    """``T(markov) v`` (or ``T(markov)^T v``) by FFT, ``markov`` ``(N, p, m)``.

    ``v`` is ``(N, m)`` (``(N, p)`` transposed) and so is the result's layout in time:
    ``y_k = sum_{j<=k} markov[k-j] v_j``. The transpose runs the adjoint filter backwards
    in time. Normwise accurate to ``eps log N``: used only for estimates.
    """
    N = markov.shape[0]
    if transpose:
        return _toeplitz_matvec(markov.transpose(0, 2, 1), v[::-1])[::-1]
    L = 1 << (2 * N - 1).bit_length()
    H = np.fft.rfft(markov, n=L, axis=0)
    V = np.fft.rfft(v, n=L, axis=0)
    return np.fft.irfft(np.einsum("fpm,fm->fp", H, V), n=L, axis=0)[:N]


def _toeplitz_norm_2_estimate(markov: np.ndarray) -> float:
    """``||T(markov)||_2``, the largest singular value, by ARPACK (``scipy.sparse.linalg.
    svds``) on the FFT products of :func:`_toeplitz_matvec`, never forming T.

    Used only for the reported ``cond(G_nominal)``; error bounds use upper bounds or reruns
    instead. ``markov`` is ``(N, p, m)``. A non-finite product (an overflowing model) gives
    that non-finite number, as the product would."""
    import scipy.sparse.linalg as spla

    N, p, m = markov.shape
    v0 = np.cos(np.arange(N * m) + 1.0)  # deterministic, generic: the same figure every run
    with np.errstate(all="ignore"):
        probe = _toeplitz_matvec(markov, v0.reshape(N, m))
    if not np.all(np.isfinite(probe)):
        return float(np.linalg.norm(probe))
    if not np.any(probe):
        return 0.0
    T = spla.LinearOperator(
        (N * p, N * m),
        matvec=lambda v: _toeplitz_matvec(markov, np.reshape(v, (N, m))).reshape(-1),
        rmatvec=lambda w: _toeplitz_matvec(markov, np.reshape(w, (N, p)), transpose=True).reshape(
            -1
        ),
        dtype=float,
    )
    if min(N * p, N * m) < 3:  # ARPACK needs k = 1 < min(shape): form so small a T
        dense = np.column_stack([T.matvec(column) for column in np.eye(N * m)])
        return float(np.linalg.norm(dense, 2))
    try:
        start = np.cos(np.arange(min(N * p, N * m)) + 1.0)  # svds starts on the smaller side
        (sigma,) = spla.svds(T, k=1, v0=start, tol=1e-10, return_singular_vectors=False)
        return float(sigma)
    except (spla.ArpackNoConvergence, spla.ArpackError):
        # ARPACK gives up on some degenerate data (an Arnoldi factorisation it cannot
        # build): a lower estimate by power iteration on T^T T instead, from the same start
        v = v0.reshape(N, m)
        estimate = 0.0
        for _ in range(100):
            v = v / np.linalg.norm(v)
            w = _toeplitz_matvec(markov, v)
            estimate = float(np.linalg.norm(w))
            if not np.isfinite(estimate) or estimate == 0.0:
                return estimate
            v = _toeplitz_matvec(markov, w, transpose=True)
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
    import scipy.linalg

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
    (``p`` outputs, ``m`` inputs); ``M`` is ``(N p, N p)``. A figure whose stated error
    (see the module docstring) exceeds ``tolerance`` relative to ``max(value, 1)`` is
    returned as ``ill_conditioned``. Never raises for bad numbers; never returns a
    non-finite value. Raises ValueError only if the two arrays do not have one shape
    ``(N, p, m)``. Cost: O(N^2 p^3) for the sequences (three times, for the accuracy)
    and one dense symmetric eigenproblem of size ``N p`` for ``||M||_2`` (measured: 0.1 s
    at N = 100, p = 2; 1.7 s at N = 1000, p = 1; 4 s at N = 1000, p = 2 on 2 busy cores).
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
        "accuracy from a rerun on data moved by their rounding"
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
        if _singular(cond_D):
            return _not_invertible(cond_D, method)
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
    import scipy.linalg

    with np.errstate(over="ignore", invalid="ignore"):
        m_0 = scipy.linalg.solve(D_n.T, (D_n - D_a).T, check_finite=False).T
    if not np.all(np.isfinite(m_0)):
        return Figure.failed("overflow", "I - D_a D_n^{-1} is beyond the float range")
    norm_m0 = _norm_2(m_0)
    # delta m_0 = (-dD_a + (I - m_0) dD_n) D_n^{-1}, and ||D_a|| <= ||I - m_0|| ||D_n||
    perturbation = 2 * u * (1 + norm_m0) * cond_D * 2 + EPS * norm_m0
    rho, error = _eigen_error(m_0, perturbation)
    return Figure.bounded(rho, error, tolerance, f"cond(D_nominal) {cond_D:.1e}", "rho(M)")


def _operator_markov(h_a: np.ndarray, h_n: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """``(g, m)``: Markov parameters of ``G_n^{-1}`` and of ``M``, each ``(N, p, p)``.

    paper eq. 46: the first block column of ``M = T(h_n - h_a) T(g)`` holds ``M``'s Markov
    parameters ``m_k = sum_j (h_n - h_a)_j g_{k-j}``. None if either overflows.
    """
    g = _inverse_markov(h_n)
    if g is None:
        return None
    delta = h_n - h_a
    N, p, _ = g.shape
    m = np.zeros((N, p, p))
    with np.errstate(over="ignore", invalid="ignore"):
        for a in range(p):  # direct sums (np.convolve), not FFT: each lag keeps its digits
            for b in range(p):
                for c in range(p):
                    m[:, a, c] += np.convolve(delta[:, a, b], g[:, b, c])[:N]
    return (g, m) if np.all(np.isfinite(m)) else None


def _perturbed(h: np.ndarray, size: float, rng: np.random.Generator) -> np.ndarray:
    """``h`` with every entry moved independently, uniformly by up to ``size max |h|``."""
    return h + size * np.max(np.abs(h)) * rng.uniform(-1.0, 1.0, size=h.shape)


def _paper_norms(
    h_a: np.ndarray, h_n: np.ndarray, u: float, tolerance: float
) -> tuple[Figure, Figure, float | None]:
    """``||M||_2`` and ``||M||_inf`` from scaled Markov parameters ``(N, p, p)``.

    ``u`` is the worst-case relative rounding of an ``N p``-term sum (``N p eps``).
    """
    N, p, _ = h_n.shape
    result = _operator_markov(h_a, h_n)
    if result is None:
        reason = "the Markov parameters of G_nominal^{-1} or M overflow: cond(G_nominal) > 1e300"
        fig = Figure.failed("ill_conditioned", reason)
        return fig, fig, None
    g, markov_M = result
    with np.errstate(over="ignore", invalid="ignore"):
        condition = _toeplitz_norm_2_estimate(h_n) * _toeplitz_norm_2_estimate(g)
        cond_bound = _toeplitz_norm_2_bound(h_n) * _toeplitz_norm_2_bound(g)
    cond_text = f"cond(G_nominal) {condition:.1e}"
    if not (np.isfinite(condition) and np.isfinite(cond_bound)):
        fig = Figure.failed("ill_conditioned", "cond(G_nominal) overflows the float range")
        return fig, fig, None
    if EPS * cond_bound >= 0.1:
        # delta M = (-dG_a + (I - M) dG_n) G_n^{-1}: rounding of the data at eps ||G||
        # alone moves M by O(1), so nothing below is meaningful
        fig = Figure.failed(
            "ill_conditioned", f"{cond_text}: rounding of the data alone can change M by O(1)"
        )
        return fig, fig, condition

    # Attainable accuracy, a posteriori: the same computation on data moved by their own
    # rounding (every entry independently by up to sqrt(N p) eps max|h|, the typical
    # rounding of an N p-term computation), twice, times a safety factor of 4. The change
    # of M bounds the change of its norms: exactly in the inf-norm, and in the 2-norm by
    # sqrt(||dM||_1 ||dM||_inf). The worst-case first-order bound (eps cond(G_nominal)
    # times N p) is orders of magnitude larger than the errors measured on the paper's
    # plant, so it serves only as the cut-off above.
    rng = np.random.default_rng(0)  # reproducible figures
    size = np.sqrt(N * p) * EPS
    change_inf = change_2 = 0.0
    for _ in range(2):
        moved = _operator_markov(_perturbed(h_a, size, rng), _perturbed(h_n, size, rng))
        if moved is None:
            fig = Figure.failed(
                "ill_conditioned", f"{cond_text}: M overflows when the data move by rounding"
            )
            return fig, fig, condition
        dM = moved[1] - markov_M
        change_inf = max(change_inf, _toeplitz_norm_inf(dM))
        change_2 = max(change_2, _toeplitz_norm_2_bound(dM))

    norm_inf = _toeplitz_norm_inf(markov_M)
    error_inf = 4 * change_inf + u * norm_inf
    fig_inf = Figure.bounded(norm_inf, error_inf, tolerance, cond_text, "||M||_inf")
    norm_2 = _norm_2(_lifted(markov_M))
    error_2 = 4 * change_2 + u * norm_2
    fig_2 = Figure.bounded(norm_2, error_2, tolerance, cond_text, "||M||_2")
    return fig_2, fig_inf, condition


def lifted_toeplitz(markov: np.ndarray) -> np.ndarray:
    """The lifted block lower-triangular Toeplitz matrix ``(N p, N m)`` of Markov
    parameters ``(N, p, m)`` (paper eq. 17, time-major)."""
    return _lifted(np.asarray(markov, dtype=float))


def inverse_markov_parameters(markov: np.ndarray) -> np.ndarray | None:
    """Markov parameters ``(N, m, p)`` of ``G^{-1}`` for ``G``'s ``(N, p, p)`` (block forward
    substitution, the module docstring's step 1); None if they overflow."""
    return _inverse_markov(np.asarray(markov, dtype=float))


def _block_lower_triangular(X: np.ndarray, block: int) -> bool:
    """Whether ``X`` ``(n, n)`` is exactly zero above its ``block x block`` diagonal blocks."""
    n = X.shape[0]
    if n % block:
        return False
    rows = np.arange(n)[:, None] // block
    cols = np.arange(n)[None, :] // block
    return not np.any(X[cols > rows])


def _diagonal_blocks(X: np.ndarray, block: int) -> np.ndarray:
    """The distinct diagonal blocks ``(k, block, block)`` of ``X`` (a Toeplitz one has one)."""
    n = X.shape[0] // block
    blocks = X.reshape(n, block, n, block)[np.arange(n), :, np.arange(n), :]
    return np.unique(blocks, axis=0)


def operator_figures(
    M: np.ndarray, *, block: int = 1, tolerance: float = DEFAULT_TOLERANCE
) -> CriterionFigures:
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
    diagonal instead (exact). More generally, when ``M`` is exactly block lower triangular
    in ``block x block`` blocks (``block`` = noutputs for ``I - G_a L`` with a block
    lower-triangular L, e.g. P/PD-type ILC: ``M`` is then block lower-triangular
    Toeplitz), its eigenvalues are those of its diagonal blocks (the determinant of a block
    triangular matrix is the product of its diagonal blocks' determinants), and the
    spectral radius is that of the diagonal blocks, each bounded as above: for ILC-PD,
    ``rho(I - (C B_d)(kp + kd))``. ``condition_nominal`` is None: there is no nominal model.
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
    elif block > 1 and _block_lower_triangular(X, block):
        try:
            rho, error = 0.0, 0.0
            for diagonal in _diagonal_blocks(X, block):
                # a block moves by no more than M: the same perturbation bound as below
                rho_i, error_i = _eigen_error(diagonal, u * norm_2)
                rho, error = max(rho, rho_i), max(error, error_i)
            fig_rho = judged(rho, error, "block lower triangular: its diagonal blocks", "rho(M)")
        except np.linalg.LinAlgError as error:
            fig_rho = Figure.failed("not_converged", f"eigenvalues of M did not converge: {error}")
    else:
        try:
            rho, error = _eigen_error(X, u * norm_2)
            fig_rho = judged(rho, error, "eigenvalue condition of M", "rho(M)")
        except np.linalg.LinAlgError as error:
            fig_rho = Figure.failed("not_converged", f"eigenvalues of M did not converge: {error}")
    return CriterionFigures(fig_2, fig_inf, fig_rho, None, method)


def operator_criterion(
    actual,
    nominal,
    *,
    tolerance: float = DEFAULT_TOLERANCE,
    lanczos_tol: float = 1e-10,
) -> CriterionFigures:
    """Figures of ``M = I - G_actual G_nominal^{-1}`` (eq. 46-47) for long trials, on the
    operators (:class:`ilctrack.core.operators.SimulatedLifted`, square, ``D = C B_d``
    invertible), never forming a lifted matrix. Cost: O(N) per application of M.

    * ``||M||_inf`` exactly as :func:`paper_criterion` reads it: M is block lower-triangular
      Toeplitz, so its largest row sum is that of its last block row, which holds every
      Markov parameter ``m_k`` of M; they are M applied to the ``p`` unit impulses at
      t = 0 (``p`` simulations of the inverse nominal and the actual plant).
    * ``||M||_2`` by Lanczos bidiagonalisation (ARPACK ``svds``, relative tolerance
      ``lanczos_tol``) on ``M`` and ``M^T = I - G_nominal^{-T} G_actual^T`` (time-reversed
      adjoint simulations). The residuals ``|M v - s w|`` and ``|M^T w - s v|`` of the
      returned pair bound its distance to a singular value of M (that it is the largest
      is what Lanczos from a generic start gives, not a proof).
    * the spectral radius from the first Markov parameters, as :func:`paper_criterion`.

    Stated accuracy, as in :func:`paper_criterion` a posteriori: M's Markov parameters are
    recomputed on models whose A, B, C are moved by their rounding (twice), and four times
    the largest change (plus ``N p eps``) is stated; for the 2-norm the Lanczos residual is
    added. A zero of the nominal model outside the unit circle (``inverse_growth``) makes
    the inverse not computable at all.
    """
    from ilctrack.core.operators import SimulatedLifted  # (no cycle: operators needs solve only)
    from ilctrack.core.solve import SolverFailure

    assert isinstance(actual, SimulatedLifted) and isinstance(nominal, SimulatedLifted)
    N, p, m = nominal.N, nominal.noutputs, nominal.ninputs
    method = (
        "operator path (large N): M's Markov parameters by simulating impulses through "
        "G_nominal^-1 and G_actual (inf-norm, exact row sum), Lanczos on M and M^T (2-norm), "
        "first Markov parameters (spectral radius)"
    )
    if p != m:
        return _all_failed(
            "not_square", f"G_nominal is {N * p}x{N * m} (p={p}, m={m}): no inverse", method
        )
    D_n = nominal.model.C @ nominal.model.B
    D_a = actual.model.C @ actual.model.B
    cond_D = float(np.linalg.cond(D_n))
    if _singular(cond_D):
        return _not_invertible(cond_D, method)
    u = N * p * EPS
    rho = _paper_spectral_radius(D_a, D_n, cond_D, u, tolerance)

    def M(e: np.ndarray) -> np.ndarray:
        e = np.ravel(e)
        return e - actual.matvec(nominal.solve(e))

    def MT(w: np.ndarray) -> np.ndarray:
        w = np.ravel(w)
        return w - nominal.solve_transpose(actual.rmatvec(w))

    def markov_of_M(act, nom) -> np.ndarray:
        """M's Markov parameters (N, p, p): M applied to the unit impulses at t = 0."""
        with np.errstate(over="ignore", invalid="ignore"):
            impulses = np.zeros((N * p, p))
            impulses[:p] = np.eye(p)
            columns = [impulse - act.matvec(nom.solve(impulse)) for impulse in impulses.T]
        return np.stack(columns, axis=1).reshape(N, p, p)

    try:
        markov_M = markov_of_M(actual, nominal)
        if not np.all(np.isfinite(markov_M)):
            return _all_failed("overflow", "M's Markov parameters overflow", method)
        # accuracy a posteriori, as paper_criterion: the same on models whose matrices are
        # moved by their rounding (each entry by up to sqrt(N p) eps max|entry|), twice
        rng = np.random.default_rng(0)
        size = np.sqrt(N * p) * EPS
        change_inf = change_2 = 0.0
        for _ in range(2):
            moved = markov_of_M(_moved(actual, size, rng), _moved(nominal, size, rng))
            dM = moved - markov_M
            change_inf = max(change_inf, _toeplitz_norm_inf(dM))
            change_2 = max(change_2, _toeplitz_norm_2_bound(dM))
    except SolverFailure as failure:
        return _all_failed("ill_conditioned", str(failure), method)
    norm_inf = _toeplitz_norm_inf(markov_M)
    error_inf = 4 * change_inf + u * norm_inf
    cond_text = "rerun on models moved by their rounding"
    fig_inf = Figure.bounded(norm_inf, error_inf, tolerance, cond_text, "||M||_inf")
    fig_2 = _lanczos_norm_2(M, MT, N * p, 4 * change_2 + u, tolerance, lanczos_tol)
    return CriterionFigures(fig_2, fig_inf, rho, None, method)


def _moved(op, size: float, rng: np.random.Generator):
    """The simulated operator of ``op``'s model with A, B, C moved by up to ``size`` max|X|."""
    from dataclasses import replace

    from ilctrack.core.operators import SimulatedLifted

    model = op.model
    moved = replace(
        model,
        A=_perturbed(model.A, size, rng),
        B=_perturbed(model.B, size, rng),
        C=_perturbed(model.C, size, rng),
    )
    return SimulatedLifted(moved, op.N)


def _lanczos_norm_2(
    M, MT, n: int, data_error: float, tolerance: float, lanczos_tol: float
) -> Figure:
    """||M||_2 by Lanczos, its error the residual bound plus ``data_error`` (1 + value)."""
    import scipy.sparse.linalg as spla

    op = spla.LinearOperator((n, n), matvec=M, rmatvec=MT, dtype=float)
    v0 = np.cos(np.arange(n) + 1.0)  # deterministic, generic
    try:
        w, s, vt = spla.svds(op, k=1, tol=lanczos_tol, v0=v0, maxiter=max(1000, n // 10))
    except (spla.ArpackNoConvergence, spla.ArpackError) as error:
        return Figure.failed("not_converged", f"Lanczos on M did not converge: {error}")
    sigma, left, right = float(s[0]), w[:, 0], vt[0]
    residual = max(
        float(np.linalg.norm(M(right) - sigma * left)),
        float(np.linalg.norm(MT(left) - sigma * right)),
    )
    error = residual + data_error * (1 + sigma)
    return Figure.bounded(sigma, error, tolerance, f"Lanczos residual {residual:.1e}", "||M||_2")
