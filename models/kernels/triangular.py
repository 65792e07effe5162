"""Sparse triangular solves and factorisation of I − M (seed Eq. 12), compiled.

SciPy has no fast single-vector sparse triangular solve (SuperLU's own solve costs several times a plain loop
on road graphs, ``spsolve_triangular`` far more), so the loops that dominate inference live here. Each works
on plain CSR/CSC arrays; callers in ``models.maxent.partition`` own the meaning. Scatter form (by columns)
skips the zeros of a sparse right-hand side; gather form (by rows) is faster once the vector is dense.

Conventions: a triangular factor (``Triangle``) is given *strictly* (no diagonal) as ``(indptr, indices,
weight)`` where ``weight = -entry >= 0``: the factors of an M-matrix have non-positive off-diagonals, so every
update adds a non-negative term and nothing cancels. ``inv_diag`` holds 1 / diagonal (ones for a unit factor).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from models.kernels.sparse import Sparse


class Triangle(NamedTuple):
    """A triangular factor for the solves: its strict part by columns (CSC, the scatter solves) or by rows (CSR,
    the gather solves) with ``weight`` (nnz,) = −entry ≥ 0, and ``inv_diag`` (n,) = 1 / its diagonal. The log
    domain's solves take the same tuple holding log weight and log inv_diag."""

    indptr: NDArray[np.int64]
    indices: NDArray[np.int32]
    weight: NDArray[np.float64]
    inv_diag: NDArray[np.float64]


# ---- linear domain, scatter form: column j of the factor updates the entries it touches ----------------


@njit(cache=True, nogil=True)
def forward_scatter(t: Triangle, x: NDArray[np.float64]) -> None:
    """In place: solve T y = x for lower-triangular T given by columns (CSC), entries below the diagonal."""
    indptr, indices, weight, inv_diag = t
    n = x.shape[0]
    for j in range(n):
        xj = x[j] * inv_diag[j]
        x[j] = xj
        if xj != 0.0:
            for k in range(indptr[j], indptr[j + 1]):
                x[indices[k]] += weight[k] * xj


@njit(cache=True, nogil=True, fastmath=True)
def backward_gather(t: Triangle, x: NDArray[np.float64]) -> None:
    """In place: solve T y = x for upper-triangular T given by rows (CSR), entries right of the diagonal.
    (``backward_gather_rows`` over all rows, without the row list; a row's start is the next row's end, read
    once, which matters on road networks' short rows.)"""
    indptr, indices, weight, inv_diag = t
    end = indptr[x.shape[0]]
    for i in range(x.shape[0] - 1, -1, -1):
        start = indptr[i]
        total = x[i]
        for k in range(start, end):
            total += weight[k] * x[indices[k]]
        x[i] = total * inv_diag[i]
        end = start


@njit(cache=True, nogil=True, fastmath=True)
def backward_gather_rows(t: Triangle, x: NDArray[np.float64], rows: NDArray[np.int64]) -> None:
    """``backward_gather`` over the given rows only, in the given (descending) order: the rows of disjoint
    elimination subtrees can be solved on different threads."""
    indptr, indices, weight, inv_diag = t
    for r in range(rows.shape[0]):
        i = rows[r]
        total = x[i]
        for k in range(indptr[i], indptr[i + 1]):
            total += weight[k] * x[indices[k]]
        x[i] = total * inv_diag[i]


@njit(cache=True, nogil=True)
def subtree_sizes(parent: NDArray[np.int64]) -> NDArray[np.int64]:
    """(n + 1,) sizes of elimination subtrees; parent[j] > j, n marks a root (its entry collects all)."""
    n = parent.shape[0]
    size = np.ones(n + 1, dtype=np.int64)
    for j in range(n):
        size[parent[j]] += size[j]
    return size


@njit(cache=True, nogil=True)
def inherit_labels(parent: NDArray[np.int64], label: NDArray[np.int64]) -> None:
    """In place: every unlabelled (−2) node takes its parent's label, parents first (descending order)."""
    n = parent.shape[0]
    for j in range(n - 1, -1, -1):
        if label[j] == -2:
            label[j] = label[parent[j]] if parent[j] < n else -1


@njit(cache=True, nogil=True, fastmath=True)
def _gather_row_many(t: Triangle, x: NDArray[np.float64], i: int, total: NDArray[np.float64]) -> None:
    indptr, indices, weight, inv_diag = t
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
def forward_scatter_many(t: Triangle, x: NDArray[np.float64]) -> None:
    """``forward_scatter`` for ``x`` of shape (n, r), skipping rows that are zero in every column — the
    first triangle of a solve from unit vectors touches only their elimination-tree paths."""
    indptr, indices, weight, inv_diag = t
    n, r = x.shape
    for j in range(n):
        d = inv_diag[j]
        nonzero = False
        for c in range(r):
            x[j, c] *= d
            if x[j, c] != 0.0:
                nonzero = True
        if not nonzero:
            continue
        for k in range(indptr[j], indptr[j + 1]):
            i = indices[k]
            w = weight[k]
            for c in range(r):
                x[i, c] += w * x[j, c]


@njit(cache=True, nogil=True)
def backward_gather_many_rows(t: Triangle, x: NDArray[np.float64], rows: NDArray[np.int64]) -> None:
    """``backward_gather_many`` over the given rows only, in the given order."""
    total = np.empty(x.shape[1])
    for r in range(rows.shape[0]):
        _gather_row_many(t, x, rows[r], total)


# ---- log domain, gather form: row i of the factor collects from entries already solved ------------------


@njit(cache=True, nogil=True)
def _log_row(t: Triangle, log_x: NDArray[np.float64], i: int) -> float:
    indptr, indices, log_weight = t.indptr, t.indices, t.weight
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
def forward_gather_log(t: Triangle, log_x: NDArray[np.float64]) -> None:
    """In place, in log space: solve T y = x for lower-triangular T given by rows (CSR), strictly lower."""
    n = log_x.shape[0]
    for i in range(n):
        log_x[i] = _log_row(t, log_x, i) + t.inv_diag[i]


@njit(cache=True, nogil=True)
def backward_gather_log(t: Triangle, log_x: NDArray[np.float64]) -> None:
    """In place, in log space: solve T y = x for upper-triangular T given by rows (CSR), strictly upper."""
    n = log_x.shape[0]
    for i in range(n - 1, -1, -1):
        log_x[i] = _log_row(t, log_x, i) + t.inv_diag[i]


# ---- factorisation: the numeric LU of I − M on a fixed symbolic pattern ---------------------------------


@njit(cache=True, nogil=True)
def turn_matrix_data(
    diagonal_slot: NDArray[np.int64],
    turn_slot: NDArray[np.int64],
    rewards: NDArray[np.float64],
    data: NDArray[np.float64],
) -> None:
    """Adds I − exp(r) into ``data`` (zeros on entry): 1 at each segment's diagonal slot, −exp(r_j) at turn
    j's slot (a self-loop shares its slot with the diagonal)."""
    for s in range(diagonal_slot.shape[0]):
        data[diagonal_slot[s]] += 1.0
    for j in range(turn_slot.shape[0]):
        data[turn_slot[j]] -= np.exp(rewards[j])


@njit(cache=True, nogil=True)
def lu_numeric(a: Sparse, lower: Sparse, upper: Sparse, diagonal: NDArray[np.float64]) -> int:
    """LU = A without pivoting on a known pattern (left-looking, one column at a time): A (m, m) in CSC,
    the strict lower pattern of the unit lower factor L and the strict upper pattern of U in CSC (each
    column's U rows ascending). Fills ``lower.data``, ``upper.data`` (the strict entries) and ``diagonal`` (U's).
    Returns −1, or the first column whose pivot is not positive and finite (elimination stops there).

    Column j: scatter A[:, j]; for each k of U[:, j] in ascending order, U[k, j] is final and
    L[:, k]·U[k, j] is subtracted; what remains is U[j, j] and, divided by it, L[:, j]. The work is
    Σ_j Σ_{k ∈ U[:, j]} nnz(L[:, k]) multiply-adds, with no symbolic analysis per call."""
    a_indptr, a_indices, a_data = a
    l_indptr, l_indices, l_data = lower
    u_indptr, u_indices, u_data = upper
    m = a_indptr.shape[0] - 1
    work = np.zeros(m)
    for j in range(m):
        for p in range(a_indptr[j], a_indptr[j + 1]):
            work[a_indices[p]] = a_data[p]
        for q in range(u_indptr[j], u_indptr[j + 1]):
            k = u_indices[q]
            ukj = work[k]
            work[k] = 0.0
            u_data[q] = ukj
            if ukj != 0.0:
                for p in range(l_indptr[k], l_indptr[k + 1]):
                    work[l_indices[p]] -= l_data[p] * ukj
        pivot = work[j]
        work[j] = 0.0
        if not (pivot > 0.0 and pivot < np.inf):
            return j
        diagonal[j] = pivot
        for p in range(l_indptr[j], l_indptr[j + 1]):
            i = l_indices[p]
            l_data[p] = work[i] / pivot
            work[i] = 0.0
    return -1
