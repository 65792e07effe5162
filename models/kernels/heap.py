"""The binary min-heap every compiled search shares (keys and items in two preallocated arrays, lazy
deletion by the caller), compiled."""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray


@njit(cache=True, nogil=True)
def heap_push(keys: NDArray[np.float64], items: NDArray[np.int64], size: int, key: float, item: int) -> int:
    """Pushes ``item`` with ``key`` onto the binary min-heap ``keys``/``items`` holding ``size`` entries;
    returns the new size (the arrays must have room)."""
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
def heap_pop(keys: NDArray[np.float64], items: NDArray[np.int64], size: int) -> int:
    """Drops the smallest entry (read it from ``keys[0]``/``items[0]`` first); returns the new size."""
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
