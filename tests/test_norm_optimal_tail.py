"""Norm-optimal ILC's Riccati sweep: its time-varying end run as two fixed block recursions
(issue 21) equals, to 1e-12, the sample-by-sample sweep it replaced, written out below."""

import numpy as np
import pytest

from ilctrack.controllers.ilc_norm_optimal import _riccati_gain, lifted_weights
from ilctrack.core.models import StateSpace, VaryingRecursion, propagate
from ilctrack.paper.configs import NOMINAL
from tests.conftest import random_plant


def reference_sweep(model, N, q, r, e_lifted):
    """The sweep as it was before issue 21: the last T samples in a Python loop."""
    A, B, C = model.A, model.B, model.C
    p, m, n = C.shape[0], B.shape[1], A.shape[0]
    Q, R = np.diag(q[:p]), np.diag(r[:m])
    Cx, Du = C @ A, C @ B
    P = np.zeros((n, n))
    gains = []
    while len(gains) < N:
        H = Du.T @ Q @ Du + R + B.T @ P @ B
        M = Du.T @ Q @ Cx + B.T @ P @ A
        H_inv = np.linalg.inv(H)
        K = H_inv @ M
        P_next = Cx.T @ Q @ Cx + A.T @ P @ A - M.T @ K
        P_next = (P_next + P_next.T) / 2
        gains.append((K, H_inv))
        settled = np.abs(P_next - P).max() <= 1e-14 * max(np.abs(P_next).max(), 1e-300)
        P = P_next
        if settled and len(gains) > 1:
            break
    T = len(gains) - 1
    K_ss, H_ss = gains[-1]
    F = A - B @ K_ss
    e = e_lifted.reshape(N, p)
    b_all, c_all = e @ Q @ Du, e @ Q @ Cx
    s_next, k, s = np.empty((N, n)), np.empty((N, m)), np.zeros(n)
    for t in range(N - 1, N - 1 - T, -1):
        K, H_inv = gains[N - 1 - t]
        s_next[t] = s
        b = b_all[t] + B.T @ s
        k[t] = H_inv @ b
        s = c_all[t] + A.T @ s - K.T @ b
    head = N - T
    if head > 0:
        w = (c_all[:head] - b_all[:head] @ K_ss)[::-1]
        states = propagate(F.T, np.eye(n), w, s)
        s_next[:head] = states[:head][::-1]
        k[:head] = (b_all[:head] + s_next[:head] @ B) @ H_ss.T
    du, x = np.empty((N, m)), np.zeros(n)
    if head > 0:
        xs = propagate(F, B, k[:head], x)
        du[:head] = k[:head] - xs[:head] @ K_ss.T
        x = xs[head]
    for t in range(head, N):
        K = gains[N - 1 - t][0]
        du[t] = k[t] - K @ x
        x = A @ x + B @ du[t]
    return du.reshape(-1), T


def _as_model(plant, dt):
    A, B, C = (np.asarray(plant[k], dtype=float) for k in "ABC")
    return StateSpace(A, B, C).discretize(dt)


@pytest.mark.parametrize(
    "name,N,dt,Q,R,seed",
    [
        ("paper", 4000, 1e-3, [10.0, 10.0], [0.1, 0.1], 0),
        ("paper", 300, 0.05, [1.0, 3.0], [1e-2, 2e-3], 1),  # short trial: a few tail steps
        ("random 5x2x3", 3000, 1e-3, [1.0, 2.0, 0.5], [1e-3, 1e-2], 2),
        ("random 3x1x1", 2500, 2e-3, [4.0], [1e-4], 3),
    ],
)
def test_sweep_equals_the_sample_by_sample_sweep(name, N, dt, Q, R, seed):
    rng = np.random.default_rng(seed)
    if name == "paper":
        model = _as_model(NOMINAL, dt)
    else:
        n, m, p = (int(c) for c in name.split()[1].split("x"))
        model = _as_model(random_plant(rng, n, m, p), dt)
    q = lifted_weights(Q if len(Q) > 1 else Q[0], model.noutputs, N)
    r = lifted_weights(R if len(R) > 1 else R[0], model.ninputs, N)
    apply = _riccati_gain(model, N, q, r, np.zeros_like(r))  # no input penalty (S = 0)
    for _ in range(2):  # the gains are kept across updates
        e = rng.normal(size=N * model.noutputs)
        du, T = reference_sweep(model, N, q, r, e)
        assert T > 16, T  # the time-varying end is long enough to be in blocks
        new = apply(e, np.zeros(N * model.ninputs))
        assert np.abs(new - du).max() <= 1e-12 * np.abs(du).max()


def test_varying_recursion_equals_the_loop_and_falls_back_for_large_states():
    rng = np.random.default_rng(5)
    for T, n, block in ((1, 3, 16), (33, 2, 16), (500, 4, 16), (200, 60, 16), (40, 3, 1)):
        M = 0.95 * rng.normal(size=(T, n, n)) / np.sqrt(n)
        g, y0 = rng.normal(size=(T, n)), rng.normal(size=n)
        expected = np.empty((T + 1, n))
        expected[0] = y0
        for j in range(T):
            expected[j + 1] = M[j] @ expected[j] + g[j]
        recursion = VaryingRecursion(M, block=block)
        if n == 60:
            assert recursion.block < 16  # 200 steps of 60 states: smaller blocks
        y = recursion.run(g, y0)
        assert np.abs(y - expected).max() <= 1e-12 * np.abs(expected).max()
