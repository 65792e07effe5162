"""Compiled inner loops (numba) for sparse triangular solves and turn-graph sums.

SciPy has no fast single-vector sparse triangular solve (SuperLU's own solve costs several times a plain loop
on road graphs, ``spsolve_triangular`` far more), so the few loops that dominate inference live here. Each
works on plain CSR/CSC arrays; callers in ``models.partition`` own the meaning. Scatter form (by columns)
skips the zeros of a sparse right-hand side; gather form (by rows) is faster once the vector is dense.

Conventions: a triangular factor is given *strictly* (no diagonal) as ``(indptr, indices, weight)`` where
``weight = -entry >= 0``: the factors of an M-matrix have non-positive off-diagonals, so every update adds
a non-negative term and nothing cancels. ``inv_diag`` holds 1 / diagonal (ones for a unit factor).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

# ---- linear domain, scatter form: column j of the factor updates the entries it touches ----------------


@njit(cache=True, nogil=True)
def forward_scatter(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int32],
    weight: NDArray[np.float64],
    inv_diag: NDArray[np.float64],
    x: NDArray[np.float64],
) -> None:
    """In place: solve T y = x for lower-triangular T given by columns (CSC), entries below the diagonal."""
    n = x.shape[0]
    for j in range(n):
        xj = x[j] * inv_diag[j]
        x[j] = xj
        if xj != 0.0:
            for k in range(indptr[j], indptr[j + 1]):
                x[indices[k]] += weight[k] * xj


@njit(cache=True, nogil=True)
def backward_scatter(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int32],
    weight: NDArray[np.float64],
    inv_diag: NDArray[np.float64],
    x: NDArray[np.float64],
) -> None:
    """In place: solve T y = x for upper-triangular T given by columns (CSC), entries above the diagonal."""
    n = x.shape[0]
    for j in range(n - 1, -1, -1):
        xj = x[j] * inv_diag[j]
        x[j] = xj
        if xj != 0.0:
            for k in range(indptr[j], indptr[j + 1]):
                x[indices[k]] += weight[k] * xj


@njit(cache=True, nogil=True, fastmath=True)
def forward_gather(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int32],
    weight: NDArray[np.float64],
    inv_diag: NDArray[np.float64],
    x: NDArray[np.float64],
) -> None:
    """In place: solve T y = x for lower-triangular T given by rows (CSR), entries left of the diagonal.
    Faster than scatter when x is dense."""
    n = x.shape[0]
    for i in range(n):
        total = x[i]
        for k in range(indptr[i], indptr[i + 1]):
            total += weight[k] * x[indices[k]]
        x[i] = total * inv_diag[i]


@njit(cache=True, nogil=True, fastmath=True)
def backward_gather(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int32],
    weight: NDArray[np.float64],
    inv_diag: NDArray[np.float64],
    x: NDArray[np.float64],
) -> None:
    """In place: solve T y = x for upper-triangular T given by rows (CSR), entries right of the diagonal."""
    n = x.shape[0]
    for i in range(n - 1, -1, -1):
        total = x[i]
        for k in range(indptr[i], indptr[i + 1]):
            total += weight[k] * x[indices[k]]
        x[i] = total * inv_diag[i]


@njit(cache=True, nogil=True, fastmath=True)
def _gather_row_many(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int32],
    weight: NDArray[np.float64],
    inv_diag: NDArray[np.float64],
    x: NDArray[np.float64],
    i: int,
    total: NDArray[np.float64],
) -> None:
    r = x.shape[1]
    for c in range(r):
        total[c] = x[i, c]
    for k in range(indptr[i], indptr[i + 1]):
        w = weight[k]
        j = indices[k]
        for c in range(r):
            total[c] += w * x[j, c]
    d = inv_diag[i]
    for c in range(r):
        x[i, c] = total[c] * d


@njit(cache=True, nogil=True)
def forward_gather_many(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int32],
    weight: NDArray[np.float64],
    inv_diag: NDArray[np.float64],
    x: NDArray[np.float64],
) -> None:
    """``forward_gather`` for ``x`` of shape (n, r): r right-hand sides at once (C order)."""
    total = np.empty(x.shape[1])
    for i in range(x.shape[0]):
        _gather_row_many(indptr, indices, weight, inv_diag, x, i, total)


@njit(cache=True, nogil=True)
def backward_gather_many(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int32],
    weight: NDArray[np.float64],
    inv_diag: NDArray[np.float64],
    x: NDArray[np.float64],
) -> None:
    """``backward_gather`` for ``x`` of shape (n, r)."""
    total = np.empty(x.shape[1])
    for i in range(x.shape[0] - 1, -1, -1):
        _gather_row_many(indptr, indices, weight, inv_diag, x, i, total)


@njit(cache=True, nogil=True)
def gather_log(values: NDArray[np.float64], order: NDArray[np.int64], out: NDArray[np.float64]) -> None:
    """out[order[i]] = log(values[i]): undo the solver's permutation and take logs in one pass."""
    for i in range(values.shape[0]):
        out[order[i]] = np.log(values[i])


# ---- log domain, gather form: row i of the factor collects from entries already solved ------------------


@njit(cache=True, nogil=True)
def _log_row(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int32],
    log_weight: NDArray[np.float64],
    log_x: NDArray[np.float64],
    i: int,
) -> float:
    top = log_x[i]
    for k in range(indptr[i], indptr[i + 1]):
        v = log_weight[k] + log_x[indices[k]]
        if v > top:
            top = v
    if top == -np.inf:
        return -np.inf
    total = np.exp(log_x[i] - top)
    for k in range(indptr[i], indptr[i + 1]):
        total += np.exp(log_weight[k] + log_x[indices[k]] - top)
    return top + np.log(total)


@njit(cache=True, nogil=True)
def forward_gather_log(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int32],
    log_weight: NDArray[np.float64],
    log_inv_diag: NDArray[np.float64],
    log_x: NDArray[np.float64],
) -> None:
    """In place, in log space: solve T y = x for lower-triangular T given by rows (CSR), strictly lower."""
    n = log_x.shape[0]
    for i in range(n):
        log_x[i] = _log_row(indptr, indices, log_weight, log_x, i) + log_inv_diag[i]


@njit(cache=True, nogil=True)
def backward_gather_log(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int32],
    log_weight: NDArray[np.float64],
    log_inv_diag: NDArray[np.float64],
    log_x: NDArray[np.float64],
) -> None:
    """In place, in log space: solve T y = x for upper-triangular T given by rows (CSR), strictly upper."""
    n = log_x.shape[0]
    for i in range(n - 1, -1, -1):
        log_x[i] = _log_row(indptr, indices, log_weight, log_x, i) + log_inv_diag[i]


# ---- sums over turns ----------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def turn_flow(
    sources: NDArray[np.int32],
    targets: NDArray[np.int32],
    forward: NDArray[np.float64],
    backward: NDArray[np.float64],
    scale: NDArray[np.float64],
) -> NDArray[np.float64]:
    """(k,) sum over columns c of forward[source, c] * backward[target, c] * scale[c].

    ``forward`` and ``backward`` are (m, r); with Z(o_c→·) and Z(·→g_c) and scale 1/Z(o_c→g_c), times the
    turn weight, this is the expected number of times each turn is taken, summed over r trips.
    """
    k = sources.shape[0]
    r = forward.shape[1]
    out = np.zeros(k)
    for j in range(k):
        s = sources[j]
        t = targets[j]
        total = 0.0
        for c in range(r):
            total += forward[s, c] * backward[t, c] * scale[c]
        out[j] = total
    return out
