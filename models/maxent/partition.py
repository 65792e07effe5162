"""Partition functions Z of the MaxEnt path model on the turn graph (seed Eq. 13), by sparse factorisation.

Path semantics (as in PROCAB's backward pass, where the goal adds 1 and may still be left):
a path from ``o`` to ``g`` is any sequence of segments ``o = s_0, s_1, …, s_n = g`` joined by turns,
``n ≥ 0``; it may pass ``g`` before it ends there, and the empty path (``o == g``) counts with reward 0.
Its reward is the sum of the rewards ``r = θ·f`` of its turns, and

    Z(o→g) = Σ_paths exp(reward) = [(I − A)⁻¹]_{o,g},   A_{s,t} = exp(r_{s→t}) on the turns.

So Z(·→g) solves (I − A) z = e_g and Z(o→·) solves (I − A)ᵀ y = e_o. The series converges exactly when the
spectral radius of A is below 1, which is when I − A is a non-singular M-matrix; that in turn holds exactly
when Gaussian elimination without pivoting meets only positive pivots. The factorisation is therefore also
the divergence test: a non-positive pivot raises ``DivergentRewardError``, never a NaN.

Cost: the fill-reducing ordering depends only on the network and is computed once (``TurnGraphOrdering``);
each θ needs one numeric factorisation (``PartitionSolver``), after which every Z(o→·) or Z(·→g) is a pair
of sparse triangular solves. M-matrix factors have non-positive off-diagonals, so the solves add only
non-negative terms; when a solution leaves the range of doubles (very long paths, e^-700), the same solve
runs in log space, exactly, instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pymetis
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from models import kernels
from models.errors import DivergentRewardError, NetworkError
from models.threads import ForkSafePool

#: Linear-domain solutions outside [TINY, HUGE] are recomputed in log space.
TINY = 1e-280
HUGE = 1e280
MAX_REWARD = 700.0  # exp(r) must stay finite


@dataclass(frozen=True, eq=False)
class TurnGraphOrdering:
    """A fill-reducing symmetric ordering of I − A for one network, and where each value goes.

    ``order[i]`` is the segment at position i, ``position`` its inverse. The permuted matrix P (I − A) Pᵀ is
    stored as CSC ``(indptr, indices)``; ``diagonal_slot[s]`` and ``turn_slot[j]`` give the data index that the
    diagonal of segment s and turn j add into (a self-loop turn shares its slot with the diagonal).
    """

    n_segments: int
    method: str  # which ordering won: "colamd" or "nested_dissection"
    order: NDArray[np.int64]
    position: NDArray[np.int64]
    indptr: NDArray[np.int64]
    indices: NDArray[np.int32]
    diagonal_slot: NDArray[np.int64]
    turn_slot: NDArray[np.int64]

    @classmethod
    def for_turns(cls, turn_offsets: NDArray[np.int64], turn_targets: NDArray[np.int32]) -> TurnGraphOrdering:
        """Order the turn graph given as CSR successor lists (m + 1,) and (k,)."""
        m = turn_offsets.shape[0] - 1
        k = turn_targets.shape[0]
        if m == 0:
            raise NetworkError("a partition function needs at least one segment")
        sources = np.repeat(np.arange(m), np.diff(turn_offsets))
        # Any weights with row sums below 1 give a non-singular M-matrix with the same pattern.
        out_degree = np.diff(turn_offsets)
        weight = 0.5 / max(int(out_degree.max()), 1)
        reference = sp.csc_matrix(
            (
                np.concatenate([np.ones(m), np.full(k, -weight)]),
                (np.concatenate([np.arange(m), sources]), np.concatenate([np.arange(m), turn_targets])),
            ),
            shape=(m, m),
        )
        reference.sum_duplicates()
        # Two fill-reducing orderings, and the one whose factor is smaller wins: COLAMD suits tree-like
        # street networks (Porto), nested dissection (METIS) grid-like ones (half the fill on a 300k city).
        factor = spla.splu(reference, permc_spec="COLAMD", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        candidates = {"colamd": (np.argsort(factor.perm_c).astype(np.int64), factor.L.nnz + factor.U.nnz)}
        symmetric = (abs(reference) + abs(reference).T).tocsr()
        symmetric.setdiag(0)
        symmetric.eliminate_zeros()
        adjacency = pymetis.CSRAdjacency(
            adj_starts=symmetric.indptr.astype(np.int64), adjacent=symmetric.indices.astype(np.int64)
        )
        dissection = np.asarray(pymetis.nested_dissection(adjacency)[0], dtype=np.int64)  # (perm, inverse)
        if dissection.shape == (m,) and np.array_equal(np.sort(dissection), np.arange(m)):
            permuted = reference.tocsr()[dissection][:, dissection].tocsc()
            trial = spla.splu(permuted, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
            candidates["nested_dissection"] = (dissection, trial.L.nnz + trial.U.nnz)
        method = min(candidates, key=lambda name: candidates[name][1])
        order = candidates[method][0]
        position = np.empty(m, dtype=np.int64)
        position[order] = np.arange(m)

        rows = np.concatenate([position, position[sources]])
        cols = np.concatenate([position, position[turn_targets]])
        key = cols * m + rows  # CSC order: by column, then row
        unique_keys, slot = np.unique(key, return_inverse=True)
        indices = (unique_keys % m).astype(np.int32)
        indptr = np.concatenate([[0], np.cumsum(np.bincount(unique_keys // m, minlength=m))]).astype(np.int64)
        return cls(
            n_segments=m,
            method=method,
            order=order,
            position=position,
            indptr=indptr,
            indices=indices,
            diagonal_slot=slot[:m].astype(np.int64),
            turn_slot=slot[m:].astype(np.int64),
        )

    def matrix_data(self, rewards: NDArray[np.float64]) -> NDArray[np.float64]:
        """(nnz,) the values of P (I − exp(r)) Pᵀ in this ordering's CSC slots, for turn rewards r (k,)."""
        data = np.zeros(self.indices.shape[0])
        kernels.turn_matrix_data(self.diagonal_slot, self.turn_slot, np.asarray(rewards, dtype=np.float64), data)
        return data

    @cached_property
    def pattern(self) -> FactorPattern:
        """Where the LU factors of the permuted I − A have entries (the same for every θ), found once."""
        return FactorPattern.of(self)


@dataclass(frozen=True, eq=False)
class FactorPattern:
    """The entries of the LU factors (no pivoting) of P (I − A) Pᵀ, the same for every reward vector.

    Strict lower L and strict upper U, each in CSC ``(indptr, indices)`` (U's rows ascending within a column,
    as ``kernels.lu_numeric`` needs) and by rows: ``*_by_row`` holds the CSR arrays and ``*_to_row`` the
    permutation taking CSC-ordered values to CSR order.

    Found from one SuperLU factorisation of a reference M-matrix with the same pattern: the factors of an
    M-matrix have non-positive off-diagonals, so Gaussian elimination adds only terms of one sign and nothing
    cancels — the entries it computes as non-zero are exactly the structural ones, for every θ. SuperLU's
    stored entries are kept as they are (a supernode may store a structural zero), so a SuperLU factorisation
    of any θ lays its values out entry for entry like this pattern (``PartitionSolver`` uses one when the
    elimination is big enough for SuperLU's dense supernodes to beat the compiled loop: ``SUPERNODAL_FLOPS``).
    ``flops``: the multiply-adds of one elimination, Σ_j Σ_{k ∈ U[:, j]} nnz(L[:, k])."""

    l_indptr: NDArray[np.int64]
    l_indices: NDArray[np.int32]
    u_indptr: NDArray[np.int64]
    u_indices: NDArray[np.int32]
    l_by_row: tuple[NDArray[np.int64], NDArray[np.int32]]
    u_by_row: tuple[NDArray[np.int64], NDArray[np.int32]]
    l_to_row: NDArray[np.int64]
    u_to_row: NDArray[np.int64]
    flops: int

    @classmethod
    def of(cls, ordering: TurnGraphOrdering) -> FactorPattern:
        m = ordering.n_segments
        # Row sums of A just below 1 (each turn 0.999 / out-degree of its segment): a non-singular M-matrix
        # whose elimination keeps its fill far from underflow — with small weights, fill far down the
        # elimination underflows to 0 and SuperLU drops it (on a 300k-segment city 0.1 per turn lost 98 fill
        # entries), which would leave the pattern short of what another θ needs.
        rows = ordering.indices[ordering.turn_slot]  # each turn's row: its source segment, permuted
        turns_per_row = np.bincount(rows, minlength=m).astype(np.float64)
        reference = ordering.matrix_data(np.log(0.999 / turns_per_row[rows]))
        matrix = sp.csc_matrix((reference, ordering.indices, ordering.indptr), shape=(m, m))
        factor = spla.splu(matrix, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        if not (np.array_equal(factor.perm_r, np.arange(m)) and np.array_equal(factor.perm_c, np.arange(m))):
            raise NetworkError("the reference factorisation pivoted; the solver's ordering assumption broke")
        parts = []
        for triangle, lower in ((factor.L, True), (factor.U, False)):
            triangle = triangle.tocsc()
            triangle.sort_indices()
            columns = np.repeat(np.arange(m), np.diff(triangle.indptr))
            rows = triangle.indices.astype(np.int64)
            keep = (rows > columns) if lower else (rows < columns)  # SuperLU's stored entries, zeros too
            rows, columns = rows[keep], columns[keep]
            indptr = np.concatenate([[0], np.cumsum(np.bincount(columns, minlength=m))]).astype(np.int64)
            to_row = np.lexsort((columns, rows)).astype(np.int64)
            row_indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=m))]).astype(np.int64)
            parts.append((indptr, rows.astype(np.int32), (row_indptr, columns[to_row].astype(np.int32)), to_row))
        (l_indptr, l_indices, l_by_row, l_to_row), (u_indptr, u_indices, u_by_row, u_to_row) = parts
        flops = int(np.diff(l_indptr)[u_indices].sum())
        return cls(l_indptr, l_indices, u_indptr, u_indices, l_by_row, u_by_row, l_to_row, u_to_row, flops)

    @property
    def solver_nbytes(self) -> int:
        """Bytes a solver on this pattern holds of its own in the linear domain: L's and U's entries and U's
        inverse diagonal (``PartitionSolver.nbytes``)."""
        return 8 * (self.l_indices.shape[0] + self.u_indices.shape[0] + self.l_indptr.shape[0] - 1)

    @cached_property
    def ones(self) -> NDArray[np.float64]:
        """(m,) the unit diagonal of L, shared by every solver."""
        return np.ones(self.l_indptr.shape[0] - 1)

    @cached_property
    def descending(self) -> NDArray[np.int64]:
        """(m,) the rows m − 1, …, 0: the order of a backward solve."""
        return np.arange(self.l_indptr.shape[0] - 2, -1, -1, dtype=np.int64)

    @cached_property
    def two_thread_split(self) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]] | None:
        """The rows of a two-thread backward solve (``two_thread_rows``): they depend on the pattern only."""
        return two_thread_rows((self.l_indptr, self.l_indices), self.u_by_row, self.l_indptr.shape[0] - 1)


#: a factor's pattern: (indptr, indices), by columns or by rows
_Pattern = tuple[NDArray[np.int64], NDArray[np.int32]]


#: Below this many segments a solve is too short to be worth a second thread.
PARALLEL_MIN_SEGMENTS = 50_000
_POOL = ForkSafePool(2, "procab-solve")


def two_thread_rows(
    lower_by_col: _Pattern, upper_by_row: _Pattern, n: int, balance: float = 0.55
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]] | None:
    """Rows for a two-thread backward solve: (rows first, thread 1's rows, thread 2's rows), each in
    descending order, or None when the factor gives no balanced split.

    In the elimination tree (parent of j = first later row coupled to j in L or U) a row depends only on
    its ancestors. Starting from the root, the largest subtree is opened (its root joins the rows solved
    first) until no subtree holds more than ``balance`` of what is left; the subtrees are then dealt to two
    threads by size. Nested dissection orderings split evenly after their top separators.
    """
    parent = np.full(n, n, dtype=np.int64)
    for indptr, indices in (lower_by_col, upper_by_row):
        has = np.diff(indptr) > 0
        if has.any():
            first = np.minimum.reduceat(indices.astype(np.int64), indptr[:-1][has])
            parent[has] = np.minimum(parent[has], first)
    size = kernels.subtree_sizes(parent)
    children_order = np.argsort(parent, kind="stable")
    child_start = np.searchsorted(parent[children_order], np.arange(n + 1))
    child_stop = np.searchsorted(parent[children_order], np.arange(n + 1), side="right")

    def children(node: int) -> list[int]:
        return children_order[child_start[node] : child_stop[node]].tolist()

    frontier = children(n)  # the roots
    first_rows: list[int] = []
    for _ in range(10_000):
        remaining = sum(int(size[f]) for f in frontier)
        largest = max(frontier, key=lambda f: size[f]) if frontier else None
        if largest is None or size[largest] <= balance * remaining:
            break
        frontier.remove(largest)
        first_rows.append(largest)
        frontier += children(largest)
    if len(frontier) < 2:
        return None
    label = np.full(n + 1, -2, dtype=np.int64)
    label[n] = -1
    label[np.array(first_rows, dtype=np.int64)] = -1
    load = [0, 0]
    for root in sorted(frontier, key=lambda f: -size[f]):
        side = 0 if load[0] <= load[1] else 1
        label[root] = side
        load[side] += int(size[root])
    if min(load) < 0.25 * (load[0] + load[1]):
        return None
    kernels.inherit_labels(parent, label[:n])
    descending = np.arange(n - 1, -1, -1)
    lab = label[:n][descending]
    return descending[lab == -1], descending[lab == 0], descending[lab == 1]


#: Above this many multiply-adds per elimination SuperLU's dense supernodes are used instead of the compiled
#: loop. Its numeric phase alone is faster on big factors, but laying its factors out for the solves costs as
#: much again, so the loop wins on every network measured (``benchmarks.core``) and this bound is past them.
SUPERNODAL_FLOPS = 5_000_000_000


def _superlu_factors(
    ordering: TurnGraphOrdering, rewards: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], int]:
    """The strict L and U values (in the pattern's CSC order), U's diagonal, and −1 or the first failing
    pivot, from SuperLU without pivoting on the ordering's matrix."""
    m = ordering.n_segments
    pattern = ordering.pattern
    matrix = sp.csc_matrix((ordering.matrix_data(rewards), ordering.indices, ordering.indptr), shape=(m, m))
    try:
        factor = spla.splu(matrix, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    except RuntimeError:  # an exactly singular pivot
        return np.zeros(0), np.zeros(0), np.zeros(0), 0
    if not np.array_equal(factor.perm_r, np.arange(m)):
        return np.zeros(0), np.zeros(0), np.zeros(0), 0  # SuperLU swapped a zero pivot away
    values = []
    diagonal = np.zeros(m)
    for triangle, lower, indptr, indices in (
        (factor.L, True, pattern.l_indptr, pattern.l_indices),
        (factor.U, False, pattern.u_indptr, pattern.u_indices),
    ):
        triangle = triangle.tocsc()
        triangle.sort_indices()
        columns = np.repeat(np.arange(m), np.diff(triangle.indptr))
        rows = triangle.indices
        if not lower:
            on_diagonal = rows == columns
            diagonal[columns[on_diagonal]] = triangle.data[on_diagonal]
        keep = rows > columns if lower else rows < columns
        if keep.sum() == indptr[-1] and np.array_equal(rows[keep], indices):
            values.append(np.ascontiguousarray(triangle.data[keep]))
            continue
        # SuperLU drops fill that underflowed to 0: place what it kept into the pattern, zeros elsewhere.
        wanted = np.repeat(np.arange(m, dtype=np.int64), np.diff(indptr)) * m + indices
        found = columns[keep].astype(np.int64) * m + rows[keep]
        where = np.searchsorted(wanted, found)
        if where.size and (where.max() >= wanted.shape[0] or not np.array_equal(wanted[where], found)):
            raise NetworkError("SuperLU's factor has entries outside the network's factor pattern")
        placed = np.zeros(wanted.shape[0])
        placed[where] = triangle.data[keep]
        values.append(placed)
    bad = np.nonzero(~((diagonal > 0.0) & np.isfinite(diagonal)))[0]
    return values[0], values[1], diagonal, int(bad[0]) if bad.size else -1


class PartitionSolver:
    """Z(o→·) and Z(·→g) for one reward vector on one network, from a single factorisation.

    ``rewards`` (k,) is θ·f per turn. Raises ``DivergentRewardError`` when the partition function is
    infinite. Vectors are indexed by segment; results are natural logs unless a method says otherwise.
    """

    def __init__(self, ordering: TurnGraphOrdering, rewards: NDArray[np.float64]) -> None:
        rewards = np.asarray(rewards, dtype=np.float64)
        if rewards.shape != ordering.turn_slot.shape:
            raise ValueError(f"rewards must have shape ({ordering.turn_slot.shape[0]},), got {rewards.shape}")
        if not np.all(np.isfinite(rewards)):
            raise ValueError("rewards must be finite")
        if rewards.size and rewards.max() > MAX_REWARD:
            raise DivergentRewardError(f"a turn reward of {rewards.max():.1f} makes Z overflow")
        self.ordering = ordering
        m = ordering.n_segments
        pattern = ordering.pattern
        if pattern.flops > SUPERNODAL_FLOPS:
            lower, upper, diagonal, failed = _superlu_factors(ordering, rewards)
        else:
            lower = np.empty(pattern.l_indices.shape[0])
            upper = np.empty(pattern.u_indices.shape[0])
            diagonal = np.empty(m)
            failed = kernels.lu_numeric(
                kernels.Sparse(ordering.indptr, ordering.indices, ordering.matrix_data(rewards)),
                kernels.Sparse(pattern.l_indptr, pattern.l_indices, lower),
                kernels.Sparse(pattern.u_indptr, pattern.u_indices, upper),
                diagonal,
            )
        if failed >= 0:
            raise DivergentRewardError(
                "the rewards make some cycle of turns cheap enough that Z is infinite "
                "(spectral radius of exp(θ·f) ≥ 1: a non-positive pivot in I − A); increase the costs"
            )
        # Kernels take the strict factors as weights = −entry ≥ 0: L by columns and U by rows serve every
        # linear-domain solve (and its transpose); the other two layouts only the log domain (``_log_factors``).
        np.negative(lower, out=lower)
        np.negative(upper, out=upper)
        self._pattern = pattern
        self._lower_by_col = kernels.Triangle(pattern.l_indptr, pattern.l_indices, lower, pattern.ones)
        self._upper_by_row = kernels.Triangle(*pattern.u_by_row, upper[pattern.u_to_row], 1.0 / diagonal)
        self._descending = pattern.descending
        self._split = pattern.two_thread_split if m >= PARALLEL_MIN_SEGMENTS else None
        self.factor_nnz = int(lower.shape[0] + upper.shape[0] + m)

    @property
    def n_segments(self) -> int:
        return self.ordering.n_segments

    @property
    def nbytes(self) -> int:
        """Bytes this solver holds of its own (the pattern and ordering are the network's, shared)."""
        own = self._pattern.solver_nbytes
        if "_log_factors" in self.__dict__:
            lower_by_col, _, _, upper_by_row = self._log_factors
            own += sum(part.weight.nbytes for part in self._log_factors)
            own += lower_by_col.inv_diag.nbytes + upper_by_row.inv_diag.nbytes
        return int(own)

    # -- linear domain -------------------------------------------------------------------------------------
    def solve(self, rhs: NDArray[np.float64], *, transpose: bool = False) -> NDArray[np.float64]:
        """x with (I − A) x = rhs, or (I − A)ᵀ x = rhs; ``rhs`` (m,) or (m, r). Linear domain: entries may
        underflow to 0 for very long paths (see ``log_solve``)."""
        order = self.ordering.order
        x = np.ascontiguousarray(rhs[order], dtype=np.float64)
        self._solve_in_place(x, transpose)
        out = np.empty_like(x)
        out[order] = x
        return out

    def _solve_in_place(self, x: NDArray[np.float64], transpose: bool) -> None:
        """Solve in the permuted space: (L U) x = b, or (Uᵀ Lᵀ) x = b. The first triangle is applied by
        columns (rows that are zero everywhere are skipped, so unit right-hand sides cost little), the
        second, dense one by rows."""
        # columns of Uᵀ are U's rows and rows of Lᵀ are L's columns: the transposed solve reads the same arrays
        lower, upper = self._lower_by_col, self._upper_by_row
        first, second = (upper, lower) if transpose else (lower, upper)
        if x.ndim == 1:
            kernels.forward_scatter(first, x)
        else:
            kernels.forward_scatter_many(first, x)
        self._backward(second, x)

    def _backward(self, factor: kernels.Triangle, x: NDArray[np.float64]) -> None:
        """The dense backward triangle: on large networks the top of the elimination tree first, then its
        two halves on two threads (numba releases the GIL); otherwise every row, last first."""
        kernel = kernels.backward_gather_rows if x.ndim == 1 else kernels.backward_gather_many_rows
        if self._split is None:
            if x.ndim == 1:
                kernels.backward_gather(factor, x)
            else:
                kernel(factor, x, self._descending)
            return
        top, left, right = self._split
        kernel(factor, x, top)
        other = _POOL.submit(kernel, factor, x, right)
        kernel(factor, x, left)
        other.result()

    # -- log domain ----------------------------------------------------------------------------------------
    @cached_property
    def _log_factors(self) -> tuple[kernels.Triangle, kernels.Triangle, kernels.Triangle, kernels.Triangle]:
        """The factors in the log domain, in all four layouts: L and U, each by columns and by rows."""
        pattern = self._pattern
        zeros = np.zeros(self.n_segments)  # log of a unit factor's inverse diagonal
        log_inv_diag = np.log(self._upper_by_row.inv_diag)
        lower, upper_by_row = self._lower_by_col.weight, self._upper_by_row.weight
        upper = np.empty_like(upper_by_row)
        upper[pattern.u_to_row] = upper_by_row
        with np.errstate(divide="ignore"):
            return (
                kernels.Triangle(pattern.l_indptr, pattern.l_indices, np.log(lower), zeros),
                kernels.Triangle(pattern.u_indptr, pattern.u_indices, np.log(upper), log_inv_diag),
                kernels.Triangle(*pattern.l_by_row, np.log(lower[pattern.l_to_row]), zeros),
                kernels.Triangle(*pattern.u_by_row, np.log(upper_by_row), log_inv_diag),
            )

    def log_solve(self, log_rhs: NDArray[np.float64], *, transpose: bool = False) -> NDArray[np.float64]:
        """log x for a non-negative rhs given as log rhs (m,), exact over any range of magnitudes."""
        lower_by_col, upper_by_col, lower_by_row, upper_by_row = self._log_factors
        order = self.ordering.order
        log_x = np.ascontiguousarray(log_rhs[order], dtype=np.float64)
        if transpose:  # rows of Uᵀ are columns of U; rows of Lᵀ are columns of L
            kernels.forward_gather_log(upper_by_col, log_x)
            kernels.backward_gather_log(lower_by_col, log_x)
        else:
            kernels.forward_gather_log(lower_by_row, log_x)
            kernels.backward_gather_log(upper_by_row, log_x)
        out = np.empty_like(log_x)
        out[order] = log_x
        return out

    def _unit_solve(self, segment: int, transpose: bool) -> NDArray[np.float64]:
        """(m,) the linear-domain solution for a unit right-hand side at ``segment``, in the permuted order."""
        m = self.n_segments
        if not 0 <= segment < m:
            raise IndexError(f"segment {segment} is not in 0..{m - 1}")
        x = np.zeros(m)
        x[self.ordering.position[segment]] = 1.0
        self._solve_in_place(x, transpose)
        return x

    def z_from(self, origin: int) -> NDArray[np.float64] | None:
        """(m,) Z(origin→g) for every segment g in the linear domain — the partition functions themselves,
        without the logarithm ``log_z_from`` takes of each — or None when some entry leaves [TINY, HUGE] (a
        very long way to some goal; ``log_z_from`` is then exact). What a live update needs: the posterior
        is a ratio of these (``kernels.posterior_ratio``)."""
        x = self._unit_solve(origin, transpose=True)
        out = np.empty_like(x)
        return out if kernels.unpermute_within(x, self.ordering.order, TINY, HUGE, out) else None

    def _log_of_unit(self, segment: int, transpose: bool) -> NDArray[np.float64]:
        m = self.n_segments
        x = self._unit_solve(segment, transpose)
        if x.min() >= TINY and x.max() <= HUGE:
            out = np.empty(m)
            kernels.gather_log(x, self.ordering.order, out)
            return out
        log_rhs = np.full(m, -np.inf)
        log_rhs[segment] = 0.0
        return self.log_solve(log_rhs, transpose=transpose)

    def log_z_between(self, origin: int, goal: int) -> float:
        """log Z(origin→goal), one entry of (I − A)⁻¹, without a dense solve: with (I − A) = L U in the
        permuted order, Z = (U⁻ᵀ e_o) · (L⁻¹ e_g), and both are solved by columns from a unit right-hand side
        (``kernels.forward_scatter`` only works where the vector is non-zero: the elimination-tree paths
        from o and from g), a fraction of the dense backward triangle a whole row of Z needs. The log
        domain (``log_z_to``) answers when the product leaves [TINY, HUGE] (−inf when goal is unreachable).
        The entries are sums of non-negative terms (an M-matrix's factors), so nothing cancels."""
        m = self.n_segments
        for name, segment in (("origin", origin), ("goal", goal)):
            if not 0 <= segment < m:
                raise IndexError(f"{name} segment {segment} is not in 0..{m - 1}")
        position = self.ordering.position
        to_goal = np.zeros(m)
        to_goal[position[goal]] = 1.0
        kernels.forward_scatter(self._lower_by_col, to_goal)
        from_origin = np.zeros(m)
        from_origin[position[origin]] = 1.0
        kernels.forward_scatter(self._upper_by_row, from_origin)
        z = float(from_origin @ to_goal)
        if TINY <= z <= HUGE:  # not NaN, not underflowed or overflowed (nor 0: unreachable, or too far to tell)
            return float(np.log(z))
        return float(self.log_z_to(goal)[origin])

    def log_z_to(self, goal: int) -> NDArray[np.float64]:
        """(m,) log Z(s→goal) for every segment s."""
        return self._log_of_unit(goal, transpose=False)

    def log_z_from(self, origin: int) -> NDArray[np.float64]:
        """(m,) log Z(origin→g) for every segment g."""
        return self._log_of_unit(origin, transpose=True)
