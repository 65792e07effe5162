"""The served networks of one API process: each loaded once per version, on a loader thread of its own (never on
a request's), within a memory cap that evicts by least use without thrashing.

A request for a network that is not loaded starts its load (one load per network, however many ask) and waits
for it up to ``wait_s``; past that it is a 503 ``NetworkLoading`` with ``Retry-After``. Room for a new network
is made by evicting loaded networks idle for at least ``idle_s``, least recently used first; when the networks
used more recently than that fill the cap, the new one is refused with a 503 ``NetworkCapacity`` naming the
setting, instead of evicting a network in use only to load it again at its next request. A network's size is
measured once it is loaded (the arrays it holds); before that it is estimated from its segments and turns at
the bytes per element the networks loaded so far took.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field

from app.db.tables import Network
from app.memory import array_bytes
from models.errors import ProcabError

log = logging.getLogger(__name__)

#: bytes per segment-or-turn a network takes before any has been measured in this process (its arrays, graph,
#: planners and matchers' grids)
INITIAL_BYTES_PER_ELEMENT = 800.0
#: a network's resident size over the arrays it holds (Python objects, allocator slack)
OBJECT_OVERHEAD = 1.15
#: a failed load is answered with the same error for this long before it is tried again
RETRY_FAILED_S = 30.0


class NetworkCapacityError(ProcabError):
    """A network does not fit beside the networks in use within the memory cap (503 NetworkCapacity)."""

    retry_after_s = 60.0


class NetworkLoadingError(ProcabError):
    """A network is still loading after the request's wait (503 NetworkLoading, retry shortly)."""

    retry_after_s = 5.0


@dataclass
class _Entry:
    row_id: int
    name: str
    elements: int  # segments + turns
    future: Future
    last_used: float
    nbytes: int  # estimated until the load is done, then measured
    measured: bool = False


@dataclass(frozen=True)
class PoolStatus:
    """What the pool holds now, for /readyz and /metrics."""

    loaded: tuple[str, ...]
    loading: tuple[str, ...]
    failed: dict[str, str] = field(default_factory=dict)
    nbytes: int = 0
    max_bytes: int = 0
    evictions: int = 0
    refusals: int = 0


class NetworkPool:
    """Served networks by row id (one row per network version). ``load`` builds one (on the pool's threads);
    ``setting`` names the memory cap in errors. Thread-safe."""

    def __init__(
        self,
        load: Callable[[Network], object],
        *,
        max_bytes: int,
        setting: str = "PROCAB_NETWORKS_CACHE_MB",
        idle_s: float = 60.0,
        wait_s: float = 30.0,
        threads: int = 1,
        clock: Callable[[], float] = time.monotonic,
        on_evict: Callable[[int, object], None] | None = None,
    ) -> None:
        self._load, self.max_bytes, self.setting = load, int(max_bytes), setting
        self.idle_s, self.wait_s, self._clock = idle_s, wait_s, clock
        self._on_evict = on_evict or (lambda row_id, served: None)
        self._executor = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="procab-network")
        self._entries: dict[int, _Entry] = {}
        self._failed: dict[int, tuple[float, str, BaseException]] = {}
        self._lock = threading.Lock()
        self._measured_bytes = 0
        self._measured_elements = 0
        self.evictions = 0
        self.refusals = 0
        self.loads = 0

    # -- the request path -----------------------------------------------------------------------------------
    def get(self, row: Network, *, wait_s: float | None = None) -> object:
        """The served network of ``row``, loading it if needed and waiting up to ``wait_s`` (default: the
        pool's) for the load; ``NetworkLoadingError`` past that, ``NetworkCapacityError`` when it cannot fit."""
        future = self.request(row)
        wait = self.wait_s if wait_s is None else wait_s
        try:
            return future.result(timeout=wait)
        except FutureTimeout:
            raise NetworkLoadingError(
                f"network {row.name} is still loading (this process loads it once; retry in a few seconds)"
            ) from None

    def loaded(self, row_id: int) -> object | None:
        """The served network of ``row_id`` when it is loaded, else None (loads nothing)."""
        with self._lock:
            entry = self._entries.get(row_id)
        if entry is None or not entry.future.done() or entry.future.exception() is not None:
            return None
        return entry.future.result()

    def request(self, row: Network) -> Future:
        """The future of ``row``'s served network: the one loading or loaded, or a new load when there is room."""
        now = self._clock()
        with self._lock:
            entry = self._entries.get(row.id)
            if entry is not None:
                entry.last_used = now
                return entry.future
            failed = self._failed.get(row.id)
            if failed is not None and now - failed[0] < RETRY_FAILED_S:
                raise failed[2]
            elements = int(row.n_segments) + int(row.n_turns)
            need = self._estimate(elements)
            evicted = self._make_room(row, need, now)
            future: Future = Future()
            self._entries[row.id] = _Entry(row.id, row.name, elements, future, now, need)
            self.loads += 1
        for row_id, served in evicted:
            self._on_evict(row_id, served)
        self._executor.submit(self._run, row, future)
        return future

    # -- loading ----------------------------------------------------------------------------------------------
    def _run(self, row: Network, future: Future) -> None:
        started = time.perf_counter()
        try:
            served = self._load(row)
        except BaseException as exc:  # every waiter gets the error; the next request after a while retries
            with self._lock:
                self._entries.pop(row.id, None)
                self._failed[row.id] = (self._clock(), f"{type(exc).__name__}: {exc}", exc)
            log.warning("network %s (row %s) failed to load: %s", row.name, row.id, exc)
            future.set_exception(exc)
            return
        nbytes = int(OBJECT_OVERHEAD * array_bytes(served))
        with self._lock:
            entry = self._entries.get(row.id)
            if entry is not None:
                entry.nbytes, entry.measured = nbytes, True
            self._measured_bytes += nbytes
            self._measured_elements += int(row.n_segments) + int(row.n_turns)
            self._failed.pop(row.id, None)
        log.info("network %s loaded in %.2f s (%.1f MB)", row.name, time.perf_counter() - started, nbytes / 2**20)
        future.set_result(served)

    def _estimate(self, elements: int) -> int:
        per = self._measured_bytes / self._measured_elements if self._measured_elements else INITIAL_BYTES_PER_ELEMENT
        return int(per * elements)

    def _make_room(self, row: Network, need: int, now: float) -> list[tuple[int, object]]:
        """Evict idle loaded networks until ``need`` more bytes fit (under the lock); raises
        ``NetworkCapacityError`` when they cannot, evicting nothing."""
        mb = self.max_bytes / 2**20
        if need > self.max_bytes:
            self.refusals += 1
            raise NetworkCapacityError(
                f"network {row.name} needs about {math.ceil(need / 2**20)} MB, more than {self.setting}="
                f"{mb:g} allows a process: raise it"
            )
        held = sum(e.nbytes for e in self._entries.values())
        if held + need <= self.max_bytes:
            return []
        idle = sorted(
            (e for e in self._entries.values() if e.future.done() and now - e.last_used >= self.idle_s),
            key=lambda e: e.last_used,
        )
        chosen, freed = [], 0
        for entry in idle:
            if held - freed + need <= self.max_bytes:
                break
            chosen.append(entry)
            freed += entry.nbytes
        if held - freed + need > self.max_bytes:
            self.refusals += 1
            busy = sum(e.nbytes for e in self._entries.values() if e not in idle)
            raise NetworkCapacityError(
                f"network {row.name} (about {math.ceil(need / 2**20)} MB) does not fit: {math.ceil(busy / 2**20)} MB "
                f"of {self.setting}={mb:g} hold networks used in the last {self.idle_s:g} s; raise the setting or "
                f"serve fewer networks per process"
            )
        out = []
        for entry in chosen:
            del self._entries[entry.row_id]
            self.evictions += 1
            served = entry.future.result() if entry.future.exception() is None else None
            out.append((entry.row_id, served))
            log.info("network %s evicted (idle %.0f s) to load %s", entry.name, now - entry.last_used, row.name)
        return out

    # -- reporting --------------------------------------------------------------------------------------------
    def status(self) -> PoolStatus:
        with self._lock:
            entries = list(self._entries.values())
            failed = {f"row {row_id}": message for row_id, (_, message, _) in self._failed.items()}
        return PoolStatus(
            loaded=tuple(sorted(e.name for e in entries if e.future.done())),
            loading=tuple(sorted(e.name for e in entries if not e.future.done())),
            failed=failed,
            nbytes=sum(e.nbytes for e in entries),
            max_bytes=self.max_bytes,
            evictions=self.evictions,
            refusals=self.refusals,
        )

    def failure(self, row_id: int) -> str | None:
        """Why ``row_id``'s last load failed, if it did."""
        with self._lock:
            failed = self._failed.get(row_id)
        return None if failed is None else failed[1]

    def shutdown(self) -> None:
        """Stop loading: queued loads are cancelled; a load in progress finishes on its (daemon-like) thread."""
        self._executor.shutdown(wait=False, cancel_futures=True)
