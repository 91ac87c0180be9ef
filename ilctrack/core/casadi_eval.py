"""Evaluating CasADi Functions on numpy arrays without DM conversions.

CasADi's buffer interface (``Function.buffer()``) lets a Function read its inputs from and
write its outputs into numpy memory. A CasADi matrix is stored column-major, so a dense
``(rows, N)`` matrix is the C-ordered numpy array ``(N, rows)`` and a ``(rows, N cols)``
block row (what ``mapaccum`` returns for matrix outputs) is ``(N, cols, rows)``: the
transposed blocks. At N = 1000 this is about 10x faster than converting DMs.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np


def dense_outputs(function: ca.Function) -> ca.Function:
    """``function`` (of SX) with every output dense: structural zeros stored as zeros, so
    each output's memory is its whole column-major matrix (:func:`evaluate_into`)."""
    args = [ca.SX.sym(function.name_in(i), function.sparsity_in(i)) for i in range(function.n_in())]
    return ca.Function(
        function.name(),
        args,
        [ca.densify(out) for out in function.call(args)],
        function.name_in(),
        function.name_out(),
    )


def evaluate_into(
    function: ca.Function, args: Sequence[np.ndarray], results: Sequence[np.ndarray]
) -> None:
    """``function(*args)`` written into ``results`` through CasADi's buffer interface (no
    conversion to and from DM: speed, ~10x less time than the call's own at N = 1000 for
    small models). Each array is float64 and C-contiguous and holds its (dense) CasADi
    matrix column-major: a ``(rows, N)`` matrix is a ``(N, rows)`` array, a ``(rows, N
    cols)`` block row a ``(N, cols, rows)`` array. RuntimeError if the evaluation fails."""
    args = [np.ascontiguousarray(a, dtype=float) for a in args]
    for i, a in enumerate(args):
        if a.size != function.numel_in(i):
            raise ValueError(
                f"{function.name()}: input {i} has {a.size} numbers, "
                f"expected {function.numel_in(i)}"
            )
    for i, r in enumerate(results):
        if not (r.dtype == float and r.flags.c_contiguous and r.size == function.nnz_out(i)):
            raise ValueError(
                f"{function.name()}: output {i} is not a dense float64 "
                f"C-contiguous array of {function.nnz_out(i)} numbers"
            )
        if function.nnz_out(i) != function.numel_out(i):
            raise ValueError(f"{function.name()}: output {i} is sparse (dense_outputs)")
    buffer, evaluate = function.buffer()
    for i, a in enumerate(args):
        buffer.set_arg(i, memoryview(a))
    for i, r in enumerate(results):
        buffer.set_res(i, memoryview(r))
    evaluate()
    if buffer.ret() != 0:
        raise RuntimeError(f"{function.name()}: CasADi's evaluation failed")
