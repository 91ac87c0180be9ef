"""Linear time-invariant models: zero-order-hold discretisation, simulation, lifted maps.

Shapes follow :mod:`ilctrack.core.signals`. Matrices keep their textbook letters; dimensions
are ``nstates``, ``ninputs``, ``noutputs``; the sample time is ``dt``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StateSpace:
    """Continuous-time ``dx/dt = A x + B u``, ``y = C x`` (paper eq. 5-6)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray

    def discretize(self, dt: float) -> DiscreteStateSpace:
        """Exact zero-order-hold discretisation (paper eq. 11-12): ``expm(dt [[A, B], [0, 0]])
        = [[A_d, B_d], [0, I]]`` (Van Loan's block exponential). The same operations as
        ``scipy.signal.cont2discrete(..., "zoh")``, so the same bits (a test holds them
        equal), without importing scipy.signal (with scipy.stats, a second on a busy machine:
        paid by every ``learn step``)."""
        import scipy.linalg

        nstates, ninputs = self.B.shape
        A, B = np.asarray(self.A), np.asarray(self.B)
        block = np.vstack(
            (
                np.hstack((A, B)),
                np.hstack((np.zeros((ninputs, nstates)), np.zeros((ninputs, ninputs)))),
            )
        )
        exponential = scipy.linalg.expm(dt * block)[:nstates, :]
        Ad, Bd, Cd = exponential[:, :nstates], exponential[:, nstates:], self.C
        return DiscreteStateSpace(A=Ad, B=Bd, C=Cd, dt=dt)


@dataclass(frozen=True)
class DiscreteStateSpace:
    """Discrete-time ``x_{k+1} = A x_k + B u_k``, ``y_k = C x_k`` (paper eq. 11-12)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    dt: float

    @property
    def nstates(self) -> int:
        return self.A.shape[0]

    @property
    def ninputs(self) -> int:
        return self.B.shape[1]

    @property
    def noutputs(self) -> int:
        return self.C.shape[0]

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One step of eq. 11: the next state."""
        return self.A @ x + self.B @ u

    def output(self, x: np.ndarray) -> np.ndarray:
        """``y = C x`` of one state (the same method as a nonlinear model's)."""
        return self.C @ x

    def outputs(self, states: np.ndarray) -> np.ndarray:
        """``C x`` of every row of ``states`` ``(K, nstates)``: ``(K, noutputs)``."""
        return states @ self.C.T

    def simulate(self, u: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Run eq. 11-12 from ``x0`` under ``u`` ``(N, ninputs)``.

        Returns the states ``(N + 1, nstates)`` (``x_0 ... x_N``) and the outputs
        ``(N, noutputs)`` (``y_1 ... y_N``, see :mod:`ilctrack.core.signals`). The recursion
        runs in blocks (:func:`propagate`), not sample by sample in Python.
        """
        x = propagate(self.A, self.B, u, x0)
        return x, x[1:] @ self.C.T

    def markov_parameters(self, N: int) -> np.ndarray:
        """``C A^k B`` for ``k = 0 ... N-1``, shape ``(N, noutputs, ninputs)``.

        Past ``SHORT`` samples by doubling: with ``A^k B`` known for ``k < 2^j``,
        ``A^{2^j} A^k B`` gives the next ``2^j``, so there are log2(N) batched matrix
        products instead of N.
        """
        n, m = self.nstates, self.ninputs
        if N <= SHORT:  # the plain recursion (and the same rounding as ever)
            out = np.empty((N, self.noutputs, m))
            AkB = self.B.copy()
            for k in range(N):
                out[k] = self.C @ AkB
                AkB = self.A @ AkB
            return out
        AkB = np.empty((N, n, m))
        AkB[0] = self.B
        known, power = 1, self.A.copy()  # power = A^known
        while known < N:
            take = min(known, N - known)
            AkB[known : known + take] = np.matmul(power, AkB[:take])
            known += take
            if known < N:
                power = power @ power
        return np.matmul(self.C, AkB[:N])

    def lifted(self, N: int) -> np.ndarray:
        """The lifted input-output matrix ``G`` of paper eq. 17, ``(N p, N m)``.

        Block ``(i, j)`` is ``C A^{i-j} B`` for ``i >= j`` and zero above the diagonal,
        so that ``lift(y) = G @ lift(u) + d`` (eq. 14).
        """
        markov = self.markov_parameters(N)
        lag = np.arange(N)[:, None] - np.arange(N)[None, :]
        blocks = markov[np.clip(lag, 0, None)] * (lag >= 0)[:, :, None, None]
        p, m = self.noutputs, self.ninputs
        return blocks.transpose(0, 2, 1, 3).reshape(N * p, N * m)

    def free_response(self, x0: np.ndarray, N: int) -> np.ndarray:
        """``C A^k x0`` for ``k = 1 ... N``, shape ``(N, noutputs)``.

        Lifted, this is ``d`` of eq. 14. The paper's eq. 18 prints ``k = 0 ... N``
        (N + 1 blocks); ``k = 1 ... N`` is the one that fits Y = [y_1 ... y_N].
        """
        x = propagate(self.A, np.zeros((self.nstates, 1)), np.zeros((N, 1)), x0)
        return x[1:] @ self.C.T


# Samples per block of :func:`propagate`: the within-block products cost N L (n + m) n
# flops, the block starts are a recursion of N / L steps run by propagate itself (in blocks
# again). Measured at N = 100,000 on the paper's plant (CPU ms, one BLAS thread): L = 8:
# 10.0, 16: 9.8, 24: 11.0, 32: 10.8, 64: 12.4 (with the starts in a Python loop, as before:
# 19.2); 16 also at N = 1000 and 10,000.
BLOCK = 16
# Up to this many samples, simulation and Markov parameters use the plain recursion, the
# same floating-point operations in the same order as ever: the paper's N = 100 runs keep
# their numbers bit for bit. A whole-trial lifted map, one matrix-vector product, is 12x
# faster at N = 100 and equal to 1e-12, but not to the bit: on the paper's first ILC-MF
# trial its y is 3.7e-15 (17 ulps of max |y| = 1.6) from the loop's, and ILC-MF's
# Barzilai-Borwein steps amplify that: the two runs' error histories are 1e-12 apart
# (relative) after 6 updates, 1e-6 after 14, 10% after 43 (measured, issue 21). From then
# on they are different trajectories, and the count is decided by which near-miss first
# dips under the tolerance 0.01: the loop's run stops at update 184 after passing at
# 1.010 and 1.041 times the tolerance before; the map's run stops at 112. The count is a
# property of the last bit of the simulation (docs/paper-notes.md), so the short path keeps
# it: :func:`_recursion`.
SHORT = 256


def propagate(A: np.ndarray, B: np.ndarray, u: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """States ``x_0 ... x_N`` ``(N + 1, nstates)`` of ``x_{k+1} = A x_k + B u_k``.

    In blocks of ``L = BLOCK`` samples: within a block every state is a fixed linear map of
    the block's first state and inputs, ``x_{bL+j} = A^j x_{bL} + sum_{i<j} A^{j-1-i} B
    u_{bL+i}`` (one matrix product for all blocks at once); the block-start states are
    the recursion ``x_{(b+1)L} = A^L x_{bL} + T_L u_b`` of N / L steps, run by this function
    again (in blocks once there are more than ``SHORT`` of them). It is the same recursion
    (rounding apart; a test holds it to the sample-by-sample loop to 1e-12), over 100x
    faster than a Python loop over samples at N = 100,000 (``make bench``, bench.md). Up to
    ``SHORT`` samples, the plain recursion, bit for bit the loop over samples
    (:func:`_recursion`). The result may be the leading rows of a slightly longer array
    (whole blocks).
    """
    u = np.asarray(u, dtype=float)
    N, m = u.shape
    n = A.shape[0]
    if N <= SHORT:  # short: the plain recursion, the paper's rounding (see SHORT)
        x = np.empty((N + 1, n))
        x[0] = x0
        _recursion(np.asarray(A, dtype=float), np.asarray(B, dtype=float), u, x)
        return x
    L = BLOCK
    blocks = -(-N // L)
    padded = np.zeros((blocks * L, m))
    padded[:N] = u
    ub = padded.reshape(blocks, L, m)
    # Apow[j] = A^{j+1}; impulse[j] = A^j B, j = 0 ... L-1
    Apow = np.empty((L, n, n))
    Apow[0] = A
    for j in range(1, L):
        Apow[j] = A @ Apow[j - 1]
    impulse = np.empty((L, n, m))
    impulse[0] = B
    impulse[1:] = np.matmul(Apow[:-1], B)
    # T[j, i] = A^{j-i} B for i <= j: state x_{bL+j+1} from inputs u_{bL+i}
    lag = np.arange(L)[:, None] - np.arange(L)[None, :]
    T = impulse[np.clip(lag, 0, None)] * (lag >= 0)[:, :, None, None]  # (L, L, n, m)
    T = T.transpose(0, 2, 1, 3).reshape(L * n, L * m)
    # the states are written where they are returned: x holds whole blocks, its first
    # N + 1 rows are the answer
    x = np.empty((blocks * L + 1, n))
    x[0] = x0
    forced = x[1:].reshape(blocks, L * n)
    np.matmul(ub.reshape(blocks, L * m), T.T, out=forced)  # (blocks, L n)
    # the block starts are themselves x_{b+1} = A^L x_b + f_b, a recursion of `blocks`
    # steps: run by this same function (in blocks again past SHORT of them: at N = 100,000,
    # 6250 block starts in 391 blocks, whose starts run in the plain recursion after one
    # more level; a Python loop over the starts took 4 of the 19 ms with blocks of 64)
    starts = propagate(Apow[-1], np.eye(n), forced[:, (L - 1) * n :], x0)
    # x_{bL+j+1} = forced + A^{j+1} x_{bL}: one product for every block (an einsum took
    # ten times as long), added in place
    forced += starts[:-1] @ Apow.reshape(L * n, n).T
    return x[: N + 1]


def _recursion(A: np.ndarray, B: np.ndarray, u: np.ndarray, x: np.ndarray) -> None:
    """``x[k + 1] = A x[k] + B u[k]`` for ``k = 0 ... N-1``, in place, ``x[0]`` given.

    Bit for bit the loop ``x[k + 1] = A @ x[k] + B @ u[k]`` (the paper's numbers were made
    by it; a test holds the two equal on random plants, transposed matrices included), at
    half its cost or less: ``B u[k]`` for every k in one stacked ``np.matmul`` (the same
    per-sample product, numpy's matmul loop over the stack), then per sample one ``np.dot``
    and one ``np.add`` written into the row itself, with no temporaries and no indexing.
    Each product keeps numpy's own summation order (for 4 states ``(a0 x0 + a2 x2) +
    (a1 x1 + a3 x3)``, for B with 2 inputs a fused multiply-add, measured): a whole-trial
    map, or any other order, moves the last bits, and ILC-MF's count with them (SHORT)."""
    forced = list(np.matmul(B, u[:, :, None])[:, :, 0])  # B u[k], (N, nstates)
    rows = list(x)  # views of x's rows
    dot, add = np.dot, np.add
    for k in range(len(forced)):
        nxt = rows[k + 1]
        dot(A, rows[k], out=nxt)
        add(nxt, forced[k], out=nxt)


# The per-run memory a VaryingRecursion may keep for its block maps (T L n^2 doubles).
VARYING_BYTES = 32 * 2**20
VARYING_BLOCK = 16


class VaryingRecursion:
    """``y_{j+1} = M_j y_j + g_j`` for ``j = 0 ... T-1``: a time-varying linear recursion
    whose matrices ``M`` ``(T, n, n)`` are fixed once (a Riccati sweep's gains) and whose
    forcing ``g`` ``(T, n)`` changes from call to call.

    As :func:`propagate` does for a constant ``A``, in blocks of ``L`` steps: within block
    ``b`` every state is a fixed linear map of the block's first state and forcings,
    ``y_{bL+i+1} = P_{b,i} y_{bL} + sum_{l<=i} R_{b,i,l} g_{bL+l}`` with
    ``P_{b,i} = M_{bL+i} ... M_{bL}`` and ``R_{b,i,l} = M_{bL+i} ... M_{bL+l+1}``
    (``R_{b,i,i} = I``), built here once; a call is one batched product and T / L sequential
    small ones. The same recursion, rounding apart (a test holds it to the plain loop).
    When the block maps would take more than ``VARYING_BYTES``, the plain loop runs.
    """

    def __init__(self, M: np.ndarray, block: int = VARYING_BLOCK) -> None:
        M = np.asarray(M, dtype=float)
        self.steps, n, _ = M.shape
        self.M = M
        L = min(block, max(1, self.steps))
        while L > 1 and self.steps * L * n * n * 8 > VARYING_BYTES:
            L //= 2
        self.block = L
        if L == 1:
            return  # the plain loop
        blocks = -(-self.steps // L)
        padded = np.broadcast_to(np.eye(n), (blocks * L, n, n)).copy()
        padded[: self.steps] = M  # identity steps after the end: nothing read from them
        Mb = padded.reshape(blocks, L, n, n)
        P = np.empty((blocks, L, n, n))
        P[:, 0] = Mb[:, 0]
        R = np.zeros((blocks, L, L, n, n))
        R[:, 0, 0] = np.eye(n)
        for i in range(1, L):
            P[:, i] = Mb[:, i] @ P[:, i - 1]
            R[:, i, :i] = Mb[:, i, None] @ R[:, i - 1, :i]
            R[:, i, i] = np.eye(n)
        self._P = P  # (blocks, L, n, n)
        self._R = np.ascontiguousarray(R.transpose(0, 1, 3, 2, 4).reshape(blocks, L * n, L * n))
        self._blocks = blocks

    def run(self, g: np.ndarray, y0: np.ndarray) -> np.ndarray:
        """States ``y_0 ... y_T`` ``(T + 1, n)`` under the forcing ``g`` ``(T, n)``."""
        T, n = self.steps, self.M.shape[1]
        y = np.empty((T + 1, n))
        y[0] = y0
        if self.block == 1:
            for j in range(T):
                y[j + 1] = self.M[j] @ y[j] + g[j]
            return y
        L, blocks = self.block, self._blocks
        gb = np.zeros((blocks, L * n))
        gb.reshape(-1)[: T * n] = np.asarray(g, dtype=float).reshape(-1)
        forced = np.matmul(self._R, gb[:, :, None])[:, :, 0]  # (blocks, L n)
        starts = np.empty((blocks + 1, n))
        starts[0] = y0
        last_map, last_forced = self._P[:, -1], forced[:, (L - 1) * n :]
        for b in range(blocks):
            starts[b + 1] = last_map[b] @ starts[b] + last_forced[b]
        states = forced.reshape(blocks, L, n) + np.einsum("bikl,bl->bik", self._P, starts[:-1])
        y[1:] = states.reshape(blocks * L, n)[:T]
        return y
