"""Compiled inner loops (numba) for sparse triangular solves and turn-graph sums.

SciPy has no fast single-vector sparse triangular solve (SuperLU's own solve costs several times a plain loop
on road graphs, ``spsolve_triangular`` far more), so the few loops that dominate inference live here. Each
works on plain CSR/CSC arrays; callers in ``models.maxent.partition`` own the meaning. Scatter form (by columns)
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


@njit(cache=True, nogil=True, fastmath=True)
def backward_gather(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int32],
    weight: NDArray[np.float64],
    inv_diag: NDArray[np.float64],
    x: NDArray[np.float64],
) -> None:
    """In place: solve T y = x for upper-triangular T given by rows (CSR), entries right of the diagonal.
    (``backward_gather_rows`` over all rows, without the row list: 14 % faster on the hot path; a row's start
    is the next row's end, read once: another ~10 % on Porto's short rows.)"""
    end = indptr[x.shape[0]]
    for i in range(x.shape[0] - 1, -1, -1):
        start = indptr[i]
        total = x[i]
        for k in range(start, end):
            total += weight[k] * x[indices[k]]
        x[i] = total * inv_diag[i]
        end = start


@njit(cache=True, nogil=True, fastmath=True)
def backward_gather_rows(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int32],
    weight: NDArray[np.float64],
    inv_diag: NDArray[np.float64],
    x: NDArray[np.float64],
    rows: NDArray[np.int64],
) -> None:
    """``backward_gather`` over the given rows only, in the given (descending) order: the rows of disjoint
    elimination subtrees can be solved on different threads."""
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
def forward_scatter_many(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int32],
    weight: NDArray[np.float64],
    inv_diag: NDArray[np.float64],
    x: NDArray[np.float64],
) -> None:
    """``forward_scatter`` for ``x`` of shape (n, r), skipping rows that are zero in every column — the
    first triangle of a solve from unit vectors touches only their elimination-tree paths."""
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
def backward_gather_many_rows(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int32],
    weight: NDArray[np.float64],
    inv_diag: NDArray[np.float64],
    x: NDArray[np.float64],
    rows: NDArray[np.int64],
) -> None:
    """``backward_gather_many`` over the given rows only, in the given order."""
    total = np.empty(x.shape[1])
    for r in range(rows.shape[0]):
        _gather_row_many(indptr, indices, weight, inv_diag, x, rows[r], total)


# ---- natural logarithm of positive normal doubles, in SIMD lanes ------------------------------------------
# NumPy's float64 log is vectorised only for AVX-512 and numba's calls libm once per entry, so a log Z(o→·)
# spent a third of its time on logarithms (Porto: 0.17 ms of 0.55). The reduction and the minimax polynomial
# below are the classic ones of Sun's fdlibm (x = 2^k·m with m in [√2/2, √2), s = (m − 1)/(m + 1), log m =
# 2s + s·R(s²)); written as two branch-free loops that LLVM vectorises (the bit split in integer lanes, the
# polynomial in float lanes; ``error_model="numpy"`` drops the zero-division check that kept numba's loops
# scalar). Within 1 ulp of NumPy's log on positive normal inputs (tests/models/test_partition.py).

_LOG_COEFFICIENTS = (
    6.666666666666735130e-01,
    3.999999999940941908e-01,
    2.857142874366239149e-01,
    2.222219843214978396e-01,
    1.818357216161805012e-01,
    1.531383769920937332e-01,
    1.479819860511658591e-01,
)
_LN2_HI = 6.93147180369123816490e-01  # ln 2 split so that k·_LN2_HI is exact for |k| < 2^11
_LN2_LO = 1.90821492927058770002e-10
_SQRT_HALF_HIGH = 0x3FE6A09E  # the high word of √2/2
_LOG_SHIFT = (0x3FF00000 - _SQRT_HALF_HIGH) << 32  # moves [√2/2, √2) onto one binary exponent
_MANTISSA = (1 << 52) - 1
_TWO_52 = 0x4330000000000000  # the bits of 2^52: adding a small integer to them gives 2^52 + that integer


@njit(cache=True, nogil=True, error_model="numpy")
def _log_split(bits: NDArray[np.int64], mantissa_bits: NDArray[np.int64], exponent_bits: NDArray[np.int64]) -> None:
    """Integer lanes: x = 2^k·m with m in [√2/2, √2); writes m's bits and the bits of the double 2^52 + k + 1023
    (an exact int→float conversion that AVX2 lacks)."""
    for i in range(bits.shape[0]):
        b = bits[i] + _LOG_SHIFT
        biased = b >> 52
        exponent_bits[i] = _TWO_52 + biased
        mantissa_bits[i] = (b & _MANTISSA) + (_SQRT_HALF_HIGH << 32)


@njit(cache=True, nogil=True, fastmath={"contract"}, error_model="numpy")
def _log_reduced(mantissa: NDArray[np.float64], exponent: NDArray[np.float64], out: NDArray[np.float64]) -> None:
    """Float lanes: out = k·ln 2 + log m, from ``_log_split``'s halves."""
    c1, c2, c3, c4, c5, c6, c7 = _LOG_COEFFICIENTS
    for i in range(mantissa.shape[0]):
        f = mantissa[i] - 1.0
        k = exponent[i] - 4503599627371519.0  # 2^52 + 1023
        half_square = 0.5 * f * f
        s = f / (2.0 + f)
        z = s * s
        w = z * z
        r = z * (c1 + w * (c3 + w * (c5 + w * c7))) + w * (c2 + w * (c4 + w * c6))
        out[i] = s * (half_square + r) + k * _LN2_LO - half_square + f + k * _LN2_HI


@njit(cache=True, nogil=True)
def log_positive(values: NDArray[np.float64], out: NDArray[np.float64]) -> None:
    """out (n,) = log(values (n,)) for positive normal doubles (no zeros, subnormals, infinities or NaNs: the
    caller checks), within 1 ulp. ``out`` may be ``values``."""
    n = values.shape[0]
    mantissa = np.empty(n)
    exponent = np.empty(n)
    _log_split(values.view(np.int64), mantissa.view(np.int64), exponent.view(np.int64))
    _log_reduced(mantissa, exponent, out)


@njit(cache=True, nogil=True)
def gather_log(values: NDArray[np.float64], order: NDArray[np.int64], out: NDArray[np.float64]) -> None:
    """out[order[i]] = log(values[i]) for positive normal ``values`` (``log_positive``): undo the solver's
    permutation and take logs. ``values`` is overwritten with its logs."""
    log_positive(values, values)
    for i in range(values.shape[0]):
        out[order[i]] = values[i]


@njit(cache=True, nogil=True)
def unpermute_within(
    values: NDArray[np.float64], order: NDArray[np.int64], low: float, high: float, out: NDArray[np.float64]
) -> bool:
    """out[order[i]] = values[i] while every value lies in [low, high]; False (``out`` partly written) at the
    first that does not: undo the solver's permutation and check the linear range in one pass."""
    for i in range(values.shape[0]):
        v = values[i]
        if not (v >= low and v <= high):
            return False
        out[order[i]] = v
    return True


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
def trip_expected_features(
    sources: NDArray[np.int32],
    targets: NDArray[np.int32],
    forward: NDArray[np.float64],
    backward: NDArray[np.float64],
    scale: NDArray[np.float64],
    turn_weight: NDArray[np.float64],
    feature_indptr: NDArray[np.int64],
    feature_indices: NDArray[np.int32],
    feature_values: NDArray[np.float64],
    n_features: int,
) -> NDArray[np.float64]:
    """(d, r) expected feature counts of r trips at once.

    Column c: Σ_turns forward[s, c] · turn_weight · backward[t, c] · scale[c] · f_turn — with Z(o_c→·),
    exp(r), Z(·→g_c) and 1/Z(o_c→g_c), the expected number of times each turn is taken times its features.
    Features arrive as a sparse CSR (k rows), since most turns have only a few non-zero features.
    """
    k = sources.shape[0]
    r = forward.shape[1]
    out = np.zeros((n_features, r))
    coefficient = np.empty(r)
    for j in range(k):
        s = sources[j]
        t = targets[j]
        w = turn_weight[j]
        for c in range(r):
            coefficient[c] = forward[s, c] * backward[t, c] * scale[c] * w
        for p in range(feature_indptr[j], feature_indptr[j + 1]):
            column = feature_indices[p]
            value = feature_values[p]
            for c in range(r):
                out[column, c] += coefficient[c] * value
    return out


# ---- shortest paths ------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _heap_push(keys: NDArray[np.float64], items: NDArray[np.int64], size: int, key: float, item: int) -> int:
    i = size
    keys[i] = key
    items[i] = item
    while i > 0:
        parent = (i - 1) >> 1
        if keys[parent] <= keys[i]:
            break
        keys[parent], keys[i] = keys[i], keys[parent]
        items[parent], items[i] = items[i], items[parent]
        i = parent
    return size + 1


@njit(cache=True, nogil=True)
def _heap_pop(keys: NDArray[np.float64], items: NDArray[np.int64], size: int) -> int:
    size -= 1
    keys[0] = keys[size]
    items[0] = items[size]
    i = 0
    while True:
        left = 2 * i + 1
        if left >= size:
            break
        child = left
        if left + 1 < size and keys[left + 1] < keys[left]:
            child = left + 1
        if keys[i] <= keys[child]:
            break
        keys[child], keys[i] = keys[i], keys[child]
        items[child], items[i] = items[i], items[child]
        i = child
    return size


@njit(cache=True, nogil=True)
def one_to_all(
    offsets: NDArray[np.int64],
    targets: NDArray[np.int32],
    cost: NDArray[np.float64],
    source: int,
    distance: NDArray[np.float64],
) -> None:
    """Dijkstra from ``source`` over a CSR graph (``offsets`` (m + 1,), ``targets`` (k,), non-negative ``cost``
    (k,)): ``distance`` (m,) ← the cheapest cost to every vertex (+inf out of reach). Binary heap with lazy
    deletion, without the interpreter lock (scipy's ``dijkstra`` holds it: a landmark build stalled requests)."""
    distance[:] = np.inf
    keys = np.empty(targets.shape[0] + 1)
    items = np.empty(targets.shape[0] + 1, dtype=np.int64)
    distance[source] = 0.0
    size = _heap_push(keys, items, 0, 0.0, source)
    while size > 0:
        d = keys[0]
        s = items[0]
        size = _heap_pop(keys, items, size)
        if d > distance[s]:
            continue
        for j in range(offsets[s], offsets[s + 1]):
            t = targets[j]
            nd = d + cost[j]
            if nd < distance[t]:
                distance[t] = nd
                size = _heap_push(keys, items, size, nd, t)


@njit(cache=True, nogil=True)
def _haversine_rad(lon1: float, lat1: float, lon2: float, lat2: float) -> float:
    h = np.sin((lat2 - lat1) / 2.0) ** 2 + np.cos(lat1) * np.cos(lat2) * np.sin((lon2 - lon1) / 2.0) ** 2
    return 2.0 * 6_371_008.8 * np.arcsin(np.sqrt(min(h, 1.0)))


@njit(cache=True, nogil=True)
def _lower_bound(
    s: int,
    goal: int,
    end_lon_rad: NDArray[np.float64],
    end_lat_rad: NDArray[np.float64],
    cost_per_metre: float,
    from_landmark: NDArray[np.float64],
    to_landmark: NDArray[np.float64],
    landmark_scale: float,
    landmark_shift: NDArray[np.float64],
) -> float:
    """An admissible, consistent bound on the cost s→goal: the larger of the great-circle bound and the ALT
    landmark bound α·max_L max(d(L, g) − d(L, s), d(s, L) − d(g, L)) + φ(s) − φ(g) (triangle inequality), the
    landmark distances d taken under other costs (``RoutePlanner.borrow_landmarks``: α = ``landmark_scale``,
    φ = ``landmark_shift`` (m,); under the searched costs themselves α = 1, φ = 0)."""
    bound = 0.0
    if cost_per_metre > 0.0:
        bound = cost_per_metre * _haversine_rad(end_lon_rad[s], end_lat_rad[s], end_lon_rad[goal], end_lat_rad[goal])
    n_landmarks = from_landmark.shape[1]
    if n_landmarks == 0:
        return bound
    landmarks = -np.inf
    for landmark in range(n_landmarks):
        ahead = from_landmark[goal, landmark] - from_landmark[s, landmark]
        if ahead > landmarks:
            landmarks = ahead
        behind = to_landmark[s, landmark] - to_landmark[goal, landmark]
        if behind > landmarks:
            landmarks = behind
    return max(bound, landmark_scale * landmarks + landmark_shift[s] - landmark_shift[goal])


@njit(cache=True, nogil=True)
def astar(
    turn_offsets: NDArray[np.int64],
    turn_targets: NDArray[np.int32],
    turn_cost: NDArray[np.float64],
    end_lon_rad: NDArray[np.float64],
    end_lat_rad: NDArray[np.float64],
    cost_per_metre: float,
    from_landmark: NDArray[np.float64],
    to_landmark: NDArray[np.float64],
    landmark_scale: float,
    landmark_shift: NDArray[np.float64],
    origin: int,
    goal: int,
    distance: NDArray[np.float64],
    predecessor_turn: NDArray[np.int64],
) -> int:
    """A* over the turn graph from ``origin`` to ``goal`` with non-negative ``turn_cost`` (k,).

    Bounds (see ``_lower_bound``): cost_per_metre × great-circle distance between segment ends, admissible
    when no turn costs less per metre of the segment it enters (0 disables it), and landmark distances
    ``from_landmark``/``to_landmark`` (m, L), under other costs with ``landmark_scale`` and ``landmark_shift``
    (``_lower_bound``; L may be 0). ``distance`` (m,) must arrive
    filled with +inf and ``predecessor_turn`` (m,) with -1; on return they hold the search tree. Returns the
    number of segments settled, or -1 when the goal cannot be reached.
    """
    k = turn_targets.shape[0]
    keys = np.empty(k + 1)
    items = np.empty(k + 1, dtype=np.int64)
    settled_flag = np.zeros(distance.shape[0], dtype=np.bool_)
    distance[origin] = 0.0
    size = _heap_push(keys, items, 0, 0.0, origin)
    settled = 0
    while size > 0:
        s = items[0]
        size = _heap_pop(keys, items, size)
        if settled_flag[s]:
            continue  # a stale heap entry
        settled_flag[s] = True
        settled += 1
        if s == goal:
            return settled
        d = distance[s]
        for j in range(turn_offsets[s], turn_offsets[s + 1]):
            t = turn_targets[j]
            candidate = d + turn_cost[j]
            if candidate < distance[t] and not settled_flag[t]:
                distance[t] = candidate
                predecessor_turn[t] = j
                h = _lower_bound(
                    t,
                    goal,
                    end_lon_rad,
                    end_lat_rad,
                    cost_per_metre,
                    from_landmark,
                    to_landmark,
                    landmark_scale,
                    landmark_shift,
                )
                size = _heap_push(keys, items, size, candidate + h, t)
    return -1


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
def lu_numeric(
    a_indptr: NDArray[np.int64],
    a_indices: NDArray[np.int32],
    a_data: NDArray[np.float64],
    l_indptr: NDArray[np.int64],
    l_indices: NDArray[np.int32],
    u_indptr: NDArray[np.int64],
    u_indices: NDArray[np.int32],
    l_data: NDArray[np.float64],
    u_data: NDArray[np.float64],
    diagonal: NDArray[np.float64],
) -> int:
    """LU = A without pivoting on a known pattern (left-looking, one column at a time): A (m, m) in CSC,
    the strict lower pattern of the unit lower factor L and the strict upper pattern of U in CSC (each
    column's U rows ascending). Fills ``l_data``, ``u_data`` (the strict entries) and ``diagonal`` (U's).
    Returns −1, or the first column whose pivot is not positive and finite (elimination stops there).

    Column j: scatter A[:, j]; for each k of U[:, j] in ascending order, U[k, j] is final and
    L[:, k]·U[k, j] is subtracted; what remains is U[j, j] and, divided by it, L[:, j]. The work is
    Σ_j Σ_{k ∈ U[:, j]} nnz(L[:, k]) multiply-adds, with no symbolic analysis per call."""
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


@njit(cache=True, nogil=True)
def _bound_to_set(
    s: int,
    floor: float,
    to_set_from: NDArray[np.float64],
    from_set_to: NDArray[np.float64],
    from_landmark: NDArray[np.float64],
    to_landmark: NDArray[np.float64],
    landmark_scale: float,
    landmark_shift: NDArray[np.float64],
) -> float:
    """An admissible, consistent bound on min_j (d(s, t_j) + e_j) over a set of targets with end costs e:
    the larger of ``floor`` = min_j e_j and φ(s) + max_L max(A_L − α d(L, s), α d(s, L) − B_L), where
    A_L = ``to_set_from[L]`` = min_j (α d(L, t_j) + e_j − φ(t_j)) and B_L = ``from_set_to[L]`` =
    max_j (α d(t_j, L) − e_j + φ(t_j)) make ``_lower_bound``'s landmark terms hold for every j at once (a
    minimum, and a maximum, of consistent bounds is consistent); α = ``landmark_scale``, φ = ``landmark_shift``."""
    n_landmarks = from_landmark.shape[1]
    if n_landmarks == 0:
        return floor
    landmarks = -np.inf
    for landmark in range(n_landmarks):
        ahead = to_set_from[landmark] - landmark_scale * from_landmark[s, landmark]
        if ahead > landmarks:
            landmarks = ahead
        behind = landmark_scale * to_landmark[s, landmark] - from_set_to[landmark]
        if behind > landmarks:
            landmarks = behind
    return max(floor, landmark_shift[s] + landmarks)


@njit(cache=True, nogil=True)
def _set_bounds(
    targets: NDArray[np.int64],
    end_cost: NDArray[np.float64],
    included: NDArray[np.bool_],
    from_landmark: NDArray[np.float64],
    to_landmark: NDArray[np.float64],
    landmark_scale: float,
    landmark_shift: NDArray[np.float64],
    to_set_from: NDArray[np.float64],
    from_set_to: NDArray[np.float64],
) -> None:
    """Into ``to_set_from`` and ``from_set_to`` (L,): ``_bound_to_set``'s A_L and B_L over the ``targets`` (q,)
    with end costs ``end_cost`` (q,) whose segment is ``included`` (m,) (the targets a search still aims at)."""
    to_set_from[:] = np.inf
    from_set_to[:] = -np.inf
    for i in range(targets.shape[0]):
        t = targets[i]
        if not included[t]:
            continue
        for landmark in range(from_landmark.shape[1]):
            ahead = landmark_scale * from_landmark[t, landmark] + end_cost[i] - landmark_shift[t]
            to_set_from[landmark] = min(to_set_from[landmark], ahead)
            behind = landmark_scale * to_landmark[t, landmark] - end_cost[i] + landmark_shift[t]
            from_set_to[landmark] = max(from_set_to[landmark], behind)


@njit(cache=True, nogil=True)
def cheapest_to_any(
    turn_offsets: NDArray[np.int64],
    turn_targets: NDArray[np.int32],
    turn_cost: NDArray[np.float64],
    sources: NDArray[np.int64],
    start_cost: NDArray[np.float64],
    targets: NDArray[np.int64],
    end_cost: NDArray[np.float64],
    from_landmark: NDArray[np.float64],
    to_landmark: NDArray[np.float64],
    landmark_scale: float,
    landmark_shift: NDArray[np.float64],
    distance: NDArray[np.float64],
    predecessor_turn: NDArray[np.int64],
) -> int:
    """A* from many ``sources`` (r,), each starting at its ``start_cost`` (any sign), over non-negative
    ``turn_cost`` (k,), to the cheapest total distance[t] + ``end_cost`` (any sign) over ``targets`` (q,),
    guided by landmark distances ``from_landmark``/``to_landmark`` (m, L), with ``landmark_scale`` and
    ``landmark_shift`` as in ``_lower_bound`` (L may be 0: then it is Dijkstra), through ``_bound_to_set``;
    it stops once the smallest key in the heap (distance + bound) cannot beat the best total found.
    ``distance`` (m,) must arrive filled with +inf and
    ``predecessor_turn`` (m,) with -1 (−1 stays at a start). Returns the index in ``targets`` of the best
    target, or -1 when none can be reached."""
    k = turn_targets.shape[0]
    m = distance.shape[0]
    n_landmarks = from_landmark.shape[1]
    keys = np.empty(k + sources.shape[0] + 1)
    items = np.empty(k + sources.shape[0] + 1, dtype=np.int64)
    settled_flag = np.zeros(m, dtype=np.bool_)
    target_of = np.full(m, -1, dtype=np.int64)
    floor = np.inf
    for i in range(targets.shape[0]):
        t = targets[i]
        if target_of[t] < 0 or end_cost[i] < end_cost[target_of[t]]:
            target_of[t] = i
        floor = min(floor, end_cost[i])
    to_set_from = np.empty(n_landmarks)
    from_set_to = np.empty(n_landmarks)
    _set_bounds(
        targets, end_cost, target_of >= 0, from_landmark, to_landmark, landmark_scale, landmark_shift, to_set_from,
        from_set_to,
    )  # fmt: skip
    size = 0
    for i in range(sources.shape[0]):
        s = sources[i]
        if start_cost[i] < distance[s]:
            distance[s] = start_cost[i]
            h = _bound_to_set(
                s, floor, to_set_from, from_set_to, from_landmark, to_landmark, landmark_scale, landmark_shift
            )
            size = _heap_push(keys, items, size, start_cost[i] + h, s)
    remaining = 0
    for t in range(m):
        if target_of[t] >= 0:
            remaining += 1
    best, best_index = np.inf, -1
    while size > 0 and remaining > 0:
        if keys[0] >= best:
            break
        s = items[0]
        size = _heap_pop(keys, items, size)
        if settled_flag[s]:
            continue  # a stale heap entry
        settled_flag[s] = True
        if target_of[s] >= 0:
            remaining -= 1
            total = distance[s] + end_cost[target_of[s]]
            if total < best:
                best, best_index = total, target_of[s]
        d = distance[s]
        for j in range(turn_offsets[s], turn_offsets[s + 1]):
            t = turn_targets[j]
            candidate = d + turn_cost[j]
            if candidate < distance[t] and not settled_flag[t]:
                distance[t] = candidate
                predecessor_turn[t] = j
                h = _bound_to_set(
                    t, floor, to_set_from, from_set_to, from_landmark, to_landmark, landmark_scale, landmark_shift
                )
                size = _heap_push(keys, items, size, candidate + h, t)
    return best_index


@njit(cache=True, nogil=True)
def _relax(
    s: int,
    turn_offsets: NDArray[np.int64],
    turn_targets: NDArray[np.int32],
    turn_cost: NDArray[np.float64],
    distance: NDArray[np.float64],
    settled_flag: NDArray[np.bool_],
    back: NDArray[np.int64],
    back_is_turn: bool,
    keys: NDArray[np.float64],
    items: NDArray[np.int64],
    size: int,
) -> int:
    """Dijkstra's relaxation of the turns out of settled segment ``s``: a cheaper way into a segment updates
    its distance, its way back (the turn, or ``s`` itself, by ``back_is_turn``) and the heap; returns the
    heap's size."""
    d = distance[s]
    for j in range(turn_offsets[s], turn_offsets[s + 1]):
        t = turn_targets[j]
        candidate = d + turn_cost[j]
        if candidate < distance[t] and not settled_flag[t]:
            distance[t] = candidate
            back[t] = j if back_is_turn else s
            size = _heap_push(keys, items, size, candidate, t)
    return size


@njit(cache=True, nogil=True)
def feasible_potential(
    turn_offsets: NDArray[np.int64], turn_targets: NDArray[np.int32], turn_cost: NDArray[np.float64]
) -> tuple[NDArray[np.float64], bool]:
    """(m,) π with c(s→t) + π_s − π_t ≥ 0 on every turn: shortest distances from a virtual source joined to
    every segment at cost 0, by queue-based label correction (Bellman–Ford that only rescans segments whose
    distance fell; on road networks with few negative costs this is a few passes, not m). Returns
    (π, False) if a cycle of negative cost exists (a segment corrected more than m times)."""
    m = turn_offsets.shape[0] - 1
    distance = np.zeros(m)
    queue = np.arange(m, dtype=np.int64)  # a ring buffer holding each segment at most once
    queued = np.ones(m, dtype=np.bool_)
    corrections = np.zeros(m, dtype=np.int64)
    head, size = 0, m
    while size > 0:
        s = queue[head]
        head = (head + 1) % m
        size -= 1
        queued[s] = False
        d = distance[s]
        for j in range(turn_offsets[s], turn_offsets[s + 1]):
            t = turn_targets[j]
            nd = d + turn_cost[j]
            if nd < distance[t] - 1e-12 * (1.0 + abs(nd)):
                distance[t] = nd
                corrections[t] += 1
                if corrections[t] > m:
                    return distance, False
                if not queued[t]:
                    queue[(head + size) % m] = t
                    size += 1
                    queued[t] = True
    return distance, True


# ---- rewards -------------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def turn_rewards(
    feature_indptr: NDArray[np.int64],
    feature_indices: NDArray[np.int32],
    feature_values: NDArray[np.float64],
    theta: NDArray[np.float64],
    turn_targets: NDArray[np.int32],
    segment_rewards: NDArray[np.float64],
    out: NDArray[np.float64],
) -> None:
    """In place: ``out[j]`` (k,) = θ·f_j over turn j's CSR feature row, plus ``segment_rewards[t]`` (m,) of
    the segment t it enters when that array is not empty (one pass, no (k, d) dense product)."""
    with_segments = segment_rewards.shape[0] > 0
    for j in range(out.shape[0]):
        total = 0.0
        for p in range(feature_indptr[j], feature_indptr[j + 1]):
            total += feature_values[p] * theta[feature_indices[p]]
        if with_segments:
            total += segment_rewards[turn_targets[j]]
        out[j] = total


@njit(cache=True, nogil=True)
def reweighted_costs(
    turn_offsets: NDArray[np.int64],
    turn_targets: NDArray[np.int32],
    turn_cost: NDArray[np.float64],
    potential: NDArray[np.float64],
    out: NDArray[np.float64],
) -> None:
    """In place: ``out[j]`` (k,) = max(c_j + π_s − π_t, 0) for turn j from s to t (Johnson's reweighting;
    the clip only absorbs rounding when π is a feasible potential)."""
    for s in range(turn_offsets.shape[0] - 1):
        here = potential[s]
        for j in range(turn_offsets[s], turn_offsets[s + 1]):
            out[j] = max(turn_cost[j] + here - potential[turn_targets[j]], 0.0)


# ---- best-path trees -----------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def tree_feature_sums(
    order: NDArray[np.int64],
    next_turn: NDArray[np.int64],
    turn_targets: NDArray[np.int32],
    feature_indptr: NDArray[np.int64],
    feature_indices: NDArray[np.int32],
    feature_values: NDArray[np.float64],
    out: NDArray[np.float64],
) -> None:
    """In place: ``out[s]`` (m, d) = the summed features of the best path from s to the goal of a
    shortest-path tree, where ``next_turn[s]`` is s's turn on that path (−1 at the goal and where the goal
    is out of reach: those rows stay as given, normally 0). ``order`` lists segments by increasing distance
    to the goal, so every turn's target is finished before its source."""
    for i in range(order.shape[0]):
        s = order[i]
        j = next_turn[s]
        if j < 0:
            continue
        t = turn_targets[j]
        for c in range(out.shape[1]):
            out[s, c] = out[t, c]
        for p in range(feature_indptr[j], feature_indptr[j + 1]):
            out[s, feature_indices[p]] += feature_values[p]


@njit(cache=True, nogil=True)
def power_bound(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int32],
    data: NDArray[np.float64],
    v: NDArray[np.float64],
    iterations: int,
    tol: float,
    patience: int,
    floor: float,
) -> tuple[float, float]:
    """Power iterations on (A + I) / 2 for a non-negative CSR matrix A, updating the positive start vector
    ``v`` in place; returns (the least Collatz–Wielandt bound max_s (A v)_s / v_s seen — an upper bound on
    ρ(A) for every v > 0 — and the Rayleigh estimate vᵀAv / vᵀv at the last v). Stops once the bound has not
    fallen by a relative ``tol`` for ``patience`` iterations."""
    n = v.shape[0]
    product = np.empty(n)
    best = np.inf
    estimate = np.nan
    since = 0
    for _ in range(iterations):
        bound = 0.0
        top = 0.0
        numerator = 0.0
        denominator = 0.0
        for s in range(n):
            total = 0.0
            for j in range(indptr[s], indptr[s + 1]):
                total += data[j] * v[indices[j]]
            product[s] = total
            ratio = total / v[s]
            if ratio > bound:
                bound = ratio
            numerator += total * v[s]
            denominator += v[s] * v[s]
        estimate = numerator / denominator
        if bound < best * (1.0 - tol):
            best = bound
            since = 0
        else:
            if bound < best:
                best = bound
            since += 1
            if since >= patience:
                break
        for s in range(n):
            value = 0.5 * (product[s] + v[s])
            product[s] = value
            if value > top:
                top = value
        for s in range(n):
            value = product[s] / top
            v[s] = value if value > floor else floor
    return best, min(estimate, best)


@njit(cache=True, nogil=True)
def tree_path_sums(
    order: NDArray[np.int64], predecessor: NDArray[np.int64], values: NDArray[np.float64], out: NDArray[np.float64]
) -> None:
    """In place: ``out[s]`` (m, c) = ``out[p]`` + ``values[s]`` where p = ``predecessor[s]`` is s's parent in a
    shortest-path tree from a root (−1 at the root and where out of reach: those rows stay as given).
    ``order`` lists the reached segments by increasing distance from the root, parents before children."""
    for i in range(order.shape[0]):
        s = order[i]
        p = predecessor[s]
        if p < 0:
            continue
        for c in range(out.shape[1]):
            out[s, c] = out[p, c] + values[s, c]


@njit(cache=True, nogil=True)
def sums_to_targets(
    turn_offsets: NDArray[np.int64],
    turn_targets: NDArray[np.int32],
    turn_sources: NDArray[np.int32],
    turn_cost: NDArray[np.float64],
    origin: int,
    targets: NDArray[np.int64],
    values: NDArray[np.float64],
    out: NDArray[np.float64],
    back: NDArray[np.int64],
    from_landmark: NDArray[np.float64],
    to_landmark: NDArray[np.float64],
    landmark_scale: float,
    landmark_shift: NDArray[np.float64],
) -> int:
    """In place: ``out[i]`` (q, c) = the sum of ``values`` (m, c) over the segments after ``origin`` on the
    cheapest route (non-negative ``turn_cost`` (k,)) to ``targets[i]``, from one search that stops once every
    target is settled. Rows of targets out of reach stay as given (NaN, normally). ``back`` (m,), filled with
    −1 by the caller: the turn into each settled segment on its cheapest route (the routes themselves).

    The search is an A* towards the targets not yet settled (``_bound_to_set`` on the landmark distances
    ``from_landmark``/``to_landmark`` (m, L), ``landmark_scale`` and ``landmark_shift`` as in ``_lower_bound``;
    L = 0 makes it Dijkstra's): each time a target is settled, the bound is remade for those left and the
    heap re-keyed. A minimum of consistent bounds is consistent, and under a consistent bound a settled
    segment's distance is final whichever bound settled it, so every route is a cheapest one; the search
    heads for the nearest targets and settles far fewer segments than a Dijkstra out to the farthest.
    Returns the number of segments settled."""
    k = turn_targets.shape[0]
    m = values.shape[0]
    c = values.shape[1]
    n_landmarks = from_landmark.shape[1]
    keys = np.empty(k + 1)
    items = np.empty(k + 1, dtype=np.int64)
    distance = np.full(m, np.inf)
    settled_flag = np.zeros(m, dtype=np.bool_)
    sums = np.empty((m, c))
    open_target = np.zeros(m, dtype=np.bool_)
    remaining = 0
    for i in range(targets.shape[0]):
        if not open_target[targets[i]]:
            open_target[targets[i]] = True
            remaining += 1
    no_end_cost = np.zeros(targets.shape[0])
    to_set_from = np.empty(n_landmarks)
    from_set_to = np.empty(n_landmarks)
    _set_bounds(
        targets, no_end_cost, open_target, from_landmark, to_landmark, landmark_scale, landmark_shift, to_set_from,
        from_set_to,
    )  # fmt: skip
    distance[origin] = 0.0
    sums[origin, :] = 0.0
    size = _heap_push(keys, items, 0, 0.0, origin)
    settled = 0
    while size > 0 and remaining > 0:
        s = items[0]
        size = _heap_pop(keys, items, size)
        if settled_flag[s]:
            continue  # a stale heap entry
        settled_flag[s] = True
        settled += 1
        if back[s] >= 0:
            p = turn_sources[back[s]]
            for j in range(c):
                sums[s, j] = sums[p, j] + values[s, j]
        if open_target[s]:
            open_target[s] = False
            remaining -= 1
            if remaining > 0 and n_landmarks > 0:  # aim at the targets left: re-key what is open
                _set_bounds(
                    targets, no_end_cost, open_target, from_landmark, to_landmark, landmark_scale, landmark_shift,
                    to_set_from, from_set_to,
                )  # fmt: skip
                kept = 0
                for e in range(size):
                    t = items[e]
                    if not settled_flag[t]:  # open (a segment's stale duplicates are dropped: flagged for now)
                        items[kept] = t
                        kept += 1
                        settled_flag[t] = True
                for e in range(kept):
                    settled_flag[items[e]] = False
                size = 0
                for e in range(kept):
                    t = items[e]
                    h = _bound_to_set(
                        t, 0.0, to_set_from, from_set_to, from_landmark, to_landmark, landmark_scale, landmark_shift
                    )
                    size = _heap_push(keys, items, size, distance[t] + h, t)
        d = distance[s]
        for j in range(turn_offsets[s], turn_offsets[s + 1]):
            t = turn_targets[j]
            candidate = d + turn_cost[j]
            if candidate < distance[t] and not settled_flag[t]:
                distance[t] = candidate
                back[t] = j
                h = _bound_to_set(
                    t, 0.0, to_set_from, from_set_to, from_landmark, to_landmark, landmark_scale, landmark_shift
                )
                size = _heap_push(keys, items, size, candidate + h, t)
    for i in range(targets.shape[0]):
        t = targets[i]
        if settled_flag[t]:
            for j in range(c):
                out[i, j] = sums[t, j]
    return settled


# ---- destination posterior ---------------------------------------------------------------------------------


@njit(cache=True, nogil=True, fastmath=True)
def posterior_probability(
    log_prior: NDArray[np.float64],
    log_z_from_origin: NDArray[np.float64],
    log_z_from_current: NDArray[np.float64],
    out: NDArray[np.float64],
) -> None:
    """In place: ``out`` (m,) = P(g | o→x) ∝ P(g) Z(x→g) / Z(o→g), normalised (seed Eq. 15) — the exponent of
    ``models.maxent.inference.destination_log_posterior`` in two passes; 0 where Z(x→g) = 0 or P(g) = 0."""
    m = out.shape[0]
    top = -np.inf
    for g in range(m):
        current = log_z_from_current[g]
        score = -np.inf
        if current > -np.inf and current < np.inf and log_prior[g] > -np.inf:
            score = log_prior[g] + current - log_z_from_origin[g]
        out[g] = score
        if score > top:
            top = score
    total = 0.0
    for g in range(m):
        value = np.exp(out[g] - top) if out[g] > -np.inf else 0.0
        out[g] = value
        total += value
    scale = 1.0 / total
    for g in range(m):
        out[g] *= scale


@njit(cache=True, nogil=True, fastmath=True)
def weiszfeld(
    points: NDArray[np.float64], weight: NDArray[np.float64], tol: float, max_iter: int
) -> tuple[float, float]:
    """The geometric median of (n, 2) ``points`` with (n,) ``weight`` (summing to 1): Weiszfeld's iteration from
    the weighted mean until a step is shorter than ``tol``; distances floored at 1 so it never divides by 0."""
    n = points.shape[0]
    x = 0.0
    y = 0.0
    for i in range(n):
        x += weight[i] * points[i, 0]
        y += weight[i] * points[i, 1]
    for _ in range(max_iter):
        total = 0.0
        sx = 0.0
        sy = 0.0
        for i in range(n):
            dx = points[i, 0] - x
            dy = points[i, 1] - y
            d = max(np.sqrt(dx * dx + dy * dy), 1.0)
            pull = weight[i] / d
            total += pull
            sx += pull * points[i, 0]
            sy += pull * points[i, 1]
        nx = sx / total
        ny = sy / total
        step = np.sqrt((nx - x) ** 2 + (ny - y) ** 2)
        x = nx
        y = ny
        if step < tol:
            break
    return x, y


@njit(cache=True, nogil=True, fastmath=True)
def posterior_ratio(
    prior: NDArray[np.float64],
    z_from_origin: NDArray[np.float64],
    z_from_current: NDArray[np.float64],
    out: NDArray[np.float64],
) -> bool:
    """In place: ``out`` (m,) = P(g) Z(x→g) / Z(o→g), normalised (seed Eq. 15) from linear-domain partition
    functions — no logarithm, no exponential; 0 where Z(o→g) = 0. False (``out`` unusable) when the sum is
    not a positive finite number: the caller takes the log-domain way (``posterior_probability``)."""
    m = out.shape[0]
    total = 0.0
    for g in range(m):
        value = prior[g] * z_from_current[g] / z_from_origin[g] if z_from_origin[g] > 0.0 else 0.0
        out[g] = value
        total += value
    if not (total > 0.0 and total < np.inf):
        return False
    scale = 1.0 / total
    for g in range(m):
        out[g] *= scale
    return True


#: log-spaced bins of ``_heaviest_holding``'s one pass (a cell's bin: how many of them below the heaviest)
_MASS_BINS = 512


@njit(cache=True, nogil=True)
def _heaviest_holding(cells: NDArray[np.int64], weight: NDArray[np.float64], target: float) -> NDArray[np.int64]:
    """The fewest of ``cells`` (n,), heaviest first by ``weight``, whose weights add up to ``target`` (all of
    them when they cannot): the prefix of a descending sort, found without sorting them all (numba's sort of
    5,000 cells cost half of a live update's best guess). One pass bins the cells by log weight; the bins
    above the one where the running total reaches ``target`` are kept whole, and only that bin is sorted.
    The cells come back as kept: whole bins in index order, then the boundary bin's, heaviest first."""
    n = cells.shape[0]
    if n == 0:
        return cells
    top = 0.0
    bottom = np.inf
    for j in range(n):
        w = weight[cells[j]]
        top = max(top, w)
        bottom = min(bottom, w)
    log_top = np.log(top)
    span = log_top - np.log(bottom)
    scale = (_MASS_BINS - 1) / span if span > 0.0 else 0.0
    bins = np.empty(n, dtype=np.int64)
    held = np.zeros(_MASS_BINS)
    for j in range(n):
        b = min(int((log_top - np.log(weight[cells[j]])) * scale), _MASS_BINS - 1)
        bins[j] = b
        held[b] += weight[cells[j]]
    cumulative = 0.0
    boundary = _MASS_BINS - 1
    for b in range(_MASS_BINS):
        if cumulative + held[b] >= target:
            boundary = b
            break
        cumulative += held[b]
    out = np.empty(n, dtype=np.int64)
    kept = 0
    inside = 0
    for j in range(n):
        if bins[j] < boundary:
            out[kept] = cells[j]
            kept += 1
        elif bins[j] == boundary:
            inside += 1
    edge = np.empty(inside, dtype=np.int64)
    inside = 0
    for j in range(n):
        if bins[j] == boundary:
            edge[inside] = cells[j]
            inside += 1
    edge = edge[np.argsort(-weight[edge])]
    for j in range(edge.shape[0]):  # reach the target in the boundary bin, heaviest first
        out[kept] = edge[j]
        kept += 1
        cumulative += weight[edge[j]]
        if cumulative >= target:
            break
    return out[:kept]


@njit(cache=True, nogil=True)
def pooled_median(
    cells: NDArray[np.int64],
    n_cells: int,
    probability: NDArray[np.float64],
    xy: NDArray[np.float64],
    mass: float,
    tol: float,
    max_iter: int,
) -> tuple[float, float]:
    """The geometric median of (m,) ``probability`` over (m, 2) points ``xy`` pooled into ``cells`` (m,) < n_cells,
    each cell at its probability-weighted centroid, over the heaviest cells holding ``mass`` of the total
    (``models.maxent.destinations.point_estimate``). Cells lighter than (1 − mass)·total / n_used are never
    among those kept (together they weigh less than the dropped share), so only the others are sorted."""
    weight = np.zeros(n_cells)
    sx = np.zeros(n_cells)
    sy = np.zeros(n_cells)
    total = 0.0
    for i in range(cells.shape[0]):
        c = cells[i]
        p = probability[i]
        weight[c] += p
        sx[c] += p * xy[i, 0]
        sy[c] += p * xy[i, 1]
        total += p
    used = 0
    for c in range(n_cells):
        if weight[c] > 0.0:
            used += 1
    floor = (1.0 - mass) * total / max(used, 1)
    heavy = np.empty(used, dtype=np.int64)
    n = 0
    for c in range(n_cells):
        if weight[c] > 0.0 and weight[c] >= floor:
            heavy[n] = c
            n += 1
    order = _heaviest_holding(heavy[:n], weight, mass * total)
    kept = order.shape[0]
    points = np.empty((kept, 2))
    share = np.empty(kept)
    held = 0.0
    for j in range(kept):
        c = order[j]
        points[j, 0] = sx[c] / weight[c]
        points[j, 1] = sy[c] / weight[c]
        held += weight[c]
    for j in range(kept):
        share[j] = weight[order[j]] / held
    return weiszfeld(points, share, tol, max_iter)


@njit(cache=True, nogil=True)
def claim_places(
    probability: NDArray[np.float64],
    xy: NDArray[np.float64],
    lonlat: NDArray[np.float64],
    radius: float,
    grid_origin: NDArray[np.float64],
    grid_shape: NDArray[np.int64],
    cell_start: NDArray[np.int64],
    cell_items: NDArray[np.int64],
    k: int,
    place_of: NDArray[np.int64],
    tops: NDArray[np.int64],
    totals: NDArray[np.float64],
    locations: NDArray[np.float64],
) -> int:
    """Greedy places: up to ``k`` times, the most probable point not yet claimed (the lowest index among
    equals) claims every unclaimed point within ``radius`` of it — found through a grid of square cells of
    side ``radius`` (cell c = i·ny + j of ``grid_shape`` (nx, ny) from ``grid_origin`` holds the points
    ``cell_items[cell_start[c]:cell_start[c + 1]]``), so only the 3 × 3 cells around it are looked at. One
    scan of the unclaimed points per place, no sort. ``place_of`` (m,) must arrive filled with −1 and gets
    each claimed point's place; place p's head, probability mass and probability-weighted mean (lon, lat)
    go to ``tops[p]``, ``totals[p]``, ``locations[p]`` (the head's own when the mass is 0). Returns how many
    places were made (fewer than k only when every point is claimed)."""
    m = probability.shape[0]
    nx, ny = grid_shape[0], grid_shape[1]
    r2 = radius * radius
    found = 0
    while found < k:
        top, best = -1, -np.inf
        for s in range(m):
            if place_of[s] < 0 and probability[s] > best:
                top, best = s, probability[s]
        if top < 0:
            break
        x, y = xy[top, 0], xy[top, 1]
        ci = int((x - grid_origin[0]) / radius)
        cj = int((y - grid_origin[1]) / radius)
        total, lon, lat = 0.0, 0.0, 0.0
        for i in range(max(ci - 1, 0), min(ci + 2, nx)):
            for j in range(max(cj - 1, 0), min(cj + 2, ny)):
                c = i * ny + j
                for q in range(cell_start[c], cell_start[c + 1]):
                    s = cell_items[q]
                    if place_of[s] >= 0:
                        continue
                    dx, dy = xy[s, 0] - x, xy[s, 1] - y
                    if dx * dx + dy * dy <= r2:
                        place_of[s] = found
                        w = probability[s]
                        total += w
                        lon += w * lonlat[s, 0]
                        lat += w * lonlat[s, 1]
        tops[found] = top
        totals[found] = total
        if total > 0.0:
            locations[found, 0], locations[found, 1] = lon / total, lat / total
        else:
            locations[found, 0], locations[found, 1] = lonlat[top, 0], lonlat[top, 1]
        found += 1
    return found


@njit(cache=True, nogil=True, fastmath=True)
def trip_length_weighted(
    xy: NDArray[np.float64],
    origin: int,
    density: NDArray[np.float64],
    bin_m: float,
    prior: NDArray[np.float64],
    out: NDArray[np.float64],
) -> float:
    """``out`` (m,) = prior · h(|xy − xy[origin]|) with h = ``density`` (n_bins,) over distance bins of ``bin_m``
    (the last bin takes every longer distance), in one pass; returns its sum
    (``models.maxent.destinations.TripLengthPrior``)."""
    x0, y0 = xy[origin, 0], xy[origin, 1]
    last = density.shape[0] - 1
    total = 0.0
    for i in range(prior.shape[0]):
        dx, dy = xy[i, 0] - x0, xy[i, 1] - y0
        b = min(int(np.sqrt(dx * dx + dy * dy) / bin_m), last)
        value = prior[i] * density[b]
        out[i] = value
        total += value
    return total
