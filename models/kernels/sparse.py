"""The compressed sparse matrix the kernels take whole."""

from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray


class Sparse(NamedTuple):
    """A compressed sparse matrix by columns (CSC) or by rows (CSR): ``indptr`` (n + 1,), ``indices`` and
    ``data`` (nnz,). A directed graph's adjacency is one by rows: vertex s's edges are ``indptr[s]`` up to
    ``indptr[s + 1]``, going to ``indices`` at cost ``data`` (the turn graph: segments, turns, turn costs)."""

    indptr: NDArray[np.int64]
    indices: NDArray[np.int32]
    data: NDArray[np.float64]


class _Compressed(Protocol):
    """What a SciPy CSR or CSC matrix (or sparse array) shows of itself."""

    indptr: NDArray[np.integer]
    indices: NDArray[np.integer]
    data: NDArray[np.floating]


def compressed(matrix: _Compressed) -> Sparse:
    """A SciPy CSR or CSC matrix's arrays as the kernels take them (int64 offsets, int32 indices, float64
    data; copies only where SciPy chose other types)."""
    return Sparse(
        matrix.indptr.astype(np.int64, copy=False),
        matrix.indices.astype(np.int32, copy=False),
        matrix.data.astype(np.float64, copy=False),
    )
