"""Resident memory ahead of the request path.

A weights row seen for the first time needs megabytes of new arrays (costs, factors). Where those pages come
from decides what the row costs: on a virtual machine the first touch of a page the guest never used pays the
hypervisor's fault on top of the kernel's, so a row built from fresh memory takes several times longer to build
than one built in reused memory, and glibc, which serves arrays over 128 KiB from ``mmap`` and unmaps them when
they are freed, makes even reused memory fault again.

So ``procab serve`` asks glibc (``mallopt``) for one heap shared by all threads, arrays of up to 64 MiB from
that heap and no trimming of its free top, and at startup (``Registry.warm``) it touches as much memory as
the weights cache may hold for each network — its active rows times one row's size, within the cache's cap
(``pretouch``) — before any request waits on it. Rows then take resident pages, and
an evicted row's pages serve the next one. The price: the process is resident at that size from the start
(``PROCAB_PRETOUCH=false`` turns it off). Touching pages ahead in a
background thread instead, as rows arrive, was tried: on two cores it competed with the requests and made
their tail latency worse (docs/benchmarks.md). Elsewhere than glibc this module does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util

import numpy as np
from numba import njit

# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8

#: arrays up to this size come from the heap (and go back to it), not from mmap
HEAP_ARRAYS_UP_TO = 64 * 2**20
PAGE = 4096
CHUNK = 8 * 2**20


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        libc = ctypes.CDLL(name)
        libc.mallopt  # noqa: B018  (glibc and musl have it; others may not)
    except (OSError, AttributeError):
        return None
    return libc


def keep_freed_memory() -> bool:
    """Ask glibc for one heap shared by all threads (so pages one thread touched serve another), arrays of up
    to ``HEAP_ARRAYS_UP_TO`` from it, and freed memory kept rather than returned; True when glibc accepted.
    Call it before the request threads start (a thread keeps the heap it first allocated from)."""
    libc = _libc()
    if libc is None:
        return False
    settings = ((_M_ARENA_MAX, 1), (_M_MMAP_THRESHOLD, HEAP_ARRAYS_UP_TO), (_M_TRIM_THRESHOLD, 2**31 - 1))
    return all(libc.mallopt(ctypes.c_int(key), ctypes.c_int(value)) == 1 for key, value in settings)


@njit(cache=True, nogil=True)
def _touch(buffer: np.ndarray) -> None:
    """Write one byte per page (without the GIL, so requests run while pages fault in)."""
    for i in range(0, buffer.shape[0], PAGE):
        buffer[i] = 0


def pretouch(nbytes: int) -> int:
    """Allocate, touch and free ``nbytes`` (rounded up to whole chunks) so that, with ``keep_freed_memory``
    on, the heap holds that much resident memory for later arrays; returns the bytes touched."""
    chunks = []
    for _ in range(-(-int(nbytes) // CHUNK)):
        chunk = np.empty(CHUNK, dtype=np.uint8)
        _touch(chunk)
        chunks.append(chunk)
    touched = len(chunks) * CHUNK
    del chunks  # back to the heap, resident
    return touched


def array_bytes(root: object, *, max_depth: int = 8) -> int:
    """The bytes of the numpy arrays (and scipy sparse matrices' arrays) reachable from ``root`` through
    attributes, dataclass fields, containers and queues, each array's memory counted once (a view counts
    its base); what a served network holds is nearly all arrays. Futures count their result once done."""
    import queue
    from concurrent.futures import Future

    seen: set[int] = set()
    total = 0
    stack: list[tuple[object, int]] = [(root, 0)]
    while stack:
        obj, depth = stack.pop()
        if id(obj) in seen or depth > max_depth:
            continue
        seen.add(id(obj))
        if isinstance(obj, np.ndarray):
            base = obj
            while isinstance(base.base, np.ndarray):
                base = base.base
            if base is obj or id(base) not in seen:
                seen.add(id(base))
                total += base.nbytes
            continue
        if isinstance(obj, str | bytes | int | float | bool | type(None) | type):
            continue
        if isinstance(obj, Future):
            if obj.done() and not obj.cancelled() and obj.exception() is None:
                stack.append((obj.result(), depth + 1))
            continue
        if isinstance(obj, queue.Queue):
            stack.extend((item, depth + 1) for item in list(obj.queue))
            continue
        if isinstance(obj, dict):
            stack.extend((value, depth + 1) for value in obj.values())
            continue
        if isinstance(obj, list | tuple | set | frozenset):
            stack.extend((item, depth + 1) for item in obj)
            continue
        if type(obj).__module__.split(".")[0] in ("builtins", "threading", "logging", "sqlalchemy"):
            continue
        attributes = getattr(obj, "__dict__", None)
        if attributes is not None:
            stack.extend((value, depth + 1) for value in attributes.values())
        for slot in getattr(type(obj), "__slots__", ()):
            if hasattr(obj, slot):
                stack.append((getattr(obj, slot), depth + 1))
    return total
