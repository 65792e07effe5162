"""Module-level thread pools for the numba kernels that release the GIL, safe across ``fork``."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")


class ForkSafePool:
    """A thread pool that a forked child replaces: the child inherits the object but not its threads.

    Meant for the few long-lived pools made at import time (gunicorn-style servers fork after importing).
    """

    def __init__(self, workers: int, name: str) -> None:
        self._workers = workers
        self._name = name
        self._executor = self._new()
        os.register_at_fork(after_in_child=self._renew)

    def _new(self) -> ThreadPoolExecutor:
        return ThreadPoolExecutor(max_workers=self._workers, thread_name_prefix=self._name)

    def _renew(self) -> None:
        self._executor = self._new()

    def submit(self, fn: Callable[..., R], /, *args: object) -> Future[R]:
        """Run ``fn(*args)`` on a pool thread."""
        return self._executor.submit(fn, *args)

    def map(self, fn: Callable[[T], R], items: Iterable[T]) -> Iterator[R]:
        """``fn`` over ``items`` on the pool's threads, results in order."""
        return self._executor.map(fn, items)
