"""The compressed sparse matrix the kernels take whole."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray


class Sparse(NamedTuple):
    """A compressed sparse matrix by columns (CSC) or by rows (CSR): ``indptr`` (n + 1,), ``indices`` and
    ``data`` (nnz,). A directed graph's adjacency is one by rows: vertex s's edges are ``indptr[s]`` up to
    ``indptr[s + 1]``, going to ``indices`` at cost ``data`` (the turn graph: segments, turns, turn costs)."""

    indptr: NDArray[np.int64]
    indices: NDArray[np.int32]
    data: NDArray[np.float64]
