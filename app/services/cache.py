"""The bounded in-process cache every serving service keeps its state in."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

K = TypeVar("K")
V = TypeVar("V")


def _ignore_lookup(name: str, hit: bool) -> None:
    return None


def _ignore_solve(kind: str, seconds: float) -> None:
    return None


@dataclass(frozen=True)
class Observers:
    """What the serving services report as they work (the process's metrics): each cache lookup (the cache's
    name, whether it hit) and the time of each solve (its kind, seconds)."""

    cache_lookup: Callable[[str, bool], None] = _ignore_lookup
    solve: Callable[[str, float], None] = _ignore_solve


@dataclass(frozen=True)
class CacheLimits:
    """How much solver state one API process keeps, and how long a request waits for a network to load (the
    ``*_cache_mb`` and ``network_load_wait_s`` settings; ``pretouch``: touch the weights cache's memory up front,
    ``app.memory``)."""

    weights_capacity: int = 4096
    weights_memory_mb: float = 512.0
    networks_memory_mb: float = 2048.0
    network_wait_s: float = 30.0
    network_idle_s: float = 60.0
    trips_capacity: int = 4096
    live_memory_mb: float = 1024.0
    pretouch: bool = False


class LRU(Generic[K, V]):
    """A small thread-safe least-recently-used cache that counts hits and misses. At most ``capacity``
    entries and, with ``weigh`` (bytes of an entry), at most ``max_bytes`` in all: the least recently used go
    first, though the entry just added always stays."""

    def __init__(
        self,
        capacity: int,
        name: str,
        on_lookup: Callable[[str, bool], None] | None = None,
        *,
        weigh: Callable[[V], int] | None = None,
        max_bytes: int | None = None,
    ) -> None:
        self.capacity, self.name = capacity, name
        self._items: OrderedDict[K, V] = OrderedDict()
        self._sizes: dict[K, int] = {}
        self._lock = threading.Lock()
        self._on_lookup = on_lookup
        self._weigh, self.max_bytes = weigh, max_bytes
        self.nbytes = 0

    def get_or_create(self, key: K, create: Callable[[], V]) -> V:
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                if self._on_lookup:
                    self._on_lookup(self.name, True)
                return self._items[key]
        if self._on_lookup:
            self._on_lookup(self.name, False)
        value = create()  # outside the lock: a slow build must not block other keys
        self.put(key, value)
        return value

    def get_current(
        self,
        key: K,
        version: Hashable,
        create: Callable[[], Any],
        refresh: Callable[[Any, Any], Any] | None = None,
    ) -> Any:
        """For a cache of ``(version, value)`` entries: the value of ``key`` when it is at ``version``, else
        ``refresh(held version, held value)`` when an older one is held and that gives a value (not None), else
        ``create()``, stored in its place. A key keeps one version (a newer one replaces it), so entries that
        newer data superseded do not accumulate until the cache is full."""
        with self._lock:
            held = self._items.get(key)
            if held is not None and held[0] == version:  # type: ignore[index]
                self._items.move_to_end(key)
                if self._on_lookup:
                    self._on_lookup(self.name, True)
                return held[1]  # type: ignore[index]
        if self._on_lookup:
            self._on_lookup(self.name, False)
        value = refresh(*held) if refresh is not None and held is not None else None  # type: ignore[misc]
        if value is None:
            value = create()
        self.put(key, (version, value))  # type: ignore[arg-type]
        return value

    def get(self, key: K) -> V | None:
        with self._lock:
            return self._items.get(key)

    def values(self) -> list[V]:
        """The entries now, least recently used first."""
        with self._lock:
            return list(self._items.values())

    def put(self, key: K, value: V) -> None:
        size = self._weigh(value) if self._weigh is not None else 0
        with self._lock:
            self.nbytes -= self._sizes.pop(key, 0)
            self._items[key] = value
            self._items.move_to_end(key)
            self._sizes[key] = size
            self.nbytes += size
            while len(self._items) > 1 and (
                len(self._items) > self.capacity or (self.max_bytes is not None and self.nbytes > self.max_bytes)
            ):
                old, _ = self._items.popitem(last=False)
                self.nbytes -= self._sizes.pop(old, 0)

    def pop(self, key: K) -> None:
        with self._lock:
            self._items.pop(key, None)
            self.nbytes -= self._sizes.pop(key, 0)

    def pop_where(self, predicate: Callable[[V], bool]) -> int:
        """Drop every entry whose value satisfies ``predicate``; returns how many went."""
        with self._lock:
            gone = [key for key, value in self._items.items() if predicate(value)]
            for key in gone:
                del self._items[key]
                self.nbytes -= self._sizes.pop(key, 0)
        return len(gone)

    def __len__(self) -> int:
        return len(self._items)
