"""The network pool: one load per network however many ask, on its own thread, within a memory cap that evicts
networks idle long enough and refuses a network rather than thrash."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from app.services.networks import NetworkCapacityError, NetworkLoadingError, NetworkPool


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def row(i: int, elements: int = 1000) -> SimpleNamespace:
    return SimpleNamespace(id=i, name=f"city-{i}", n_segments=elements // 2, n_turns=elements - elements // 2)


class Loads:
    """A stand-in loader: a network of ``size`` bytes of arrays, recording the thread and count of each load."""

    def __init__(self, size: int = 1_000_000, gate: threading.Event | None = None) -> None:
        self.size, self.gate = size, gate
        self.count: dict[int, int] = {}
        self.threads: set[str] = set()

    def __call__(self, r: SimpleNamespace) -> SimpleNamespace:
        if self.gate is not None:
            self.gate.wait(30)
        self.count[r.id] = self.count.get(r.id, 0) + 1
        self.threads.add(threading.current_thread().name)
        return SimpleNamespace(name=r.name, arrays=np.zeros(self.size // 8))


def test_many_callers_share_one_load_on_the_pools_thread():
    gate = threading.Event()
    loads = Loads(gate=gate)
    pool = NetworkPool(loads, max_bytes=100 * 2**20)
    got: list[object] = []
    callers = [threading.Thread(target=lambda: got.append(pool.get(row(1)))) for _ in range(8)]
    for caller in callers:
        caller.start()
    time.sleep(0.2)
    assert pool.status().loading == ("city-1",) and not got
    gate.set()
    for caller in callers:
        caller.join(10)
    assert len(got) == 8 and all(g is got[0] for g in got)
    assert loads.count == {1: 1}
    assert loads.threads and all(name.startswith("procab-network") for name in loads.threads)
    assert pool.status().loaded == ("city-1",)
    assert pool.status().nbytes >= 1_000_000  # measured from its arrays


def test_a_request_waits_at_most_its_wait_then_a_503_that_says_loading():
    gate = threading.Event()
    pool = NetworkPool(Loads(gate=gate), max_bytes=100 * 2**20, wait_s=0.1)
    with pytest.raises(NetworkLoadingError, match="still loading"):
        pool.get(row(1))
    gate.set()
    assert pool.get(row(1)).name == "city-1"  # the same load, now done


def test_idle_networks_make_room_and_busy_ones_refuse_a_newcomer_instead_of_thrashing():
    clock = Clock()
    size = 10 * 2**20
    loads = Loads(size=size)
    evicted: list[int] = []
    pool = NetworkPool(loads, max_bytes=int(3.5 * size), idle_s=60, clock=clock,
                       on_evict=lambda row_id, served: evicted.append(row_id))  # fmt: skip
    for i in (1, 2, 3):
        pool.get(row(i))
        clock.now += 1
    # All three were used within the idle time: a fourth does not fit and is refused, nothing is evicted.
    with pytest.raises(NetworkCapacityError, match="PROCAB_NETWORKS_CACHE_MB"):
        pool.get(row(4))
    assert evicted == [] and pool.refusals == 1
    # Asked again and again while the others are in use: refused each time, never loaded.
    for _ in range(20):
        with pytest.raises(NetworkCapacityError):
            pool.get(row(4))
        for i in (1, 2, 3):
            pool.get(row(i))
    assert 4 not in loads.count and loads.count == {1: 1, 2: 1, 3: 1}
    # Once network 1 is idle for a minute it makes room (the least recently used goes first).
    clock.now += 30
    pool.get(row(2))
    pool.get(row(3))
    clock.now += 31  # network 1 idle for 61 s, 2 and 3 for 31 s
    assert pool.get(row(4)).name == "city-4"
    assert evicted == [1]
    assert set(pool.status().loaded) == {"city-2", "city-3", "city-4"}
    assert loads.count == {1: 1, 2: 1, 3: 1, 4: 1}


def test_a_network_larger_than_the_cap_is_refused_naming_the_setting():
    pool = NetworkPool(Loads(), max_bytes=2**20)
    with pytest.raises(NetworkCapacityError, match=r"more than PROCAB_NETWORKS_CACHE_MB=1 allows"):
        pool.get(row(1, elements=10**7))


def test_a_failed_load_is_answered_with_its_error_and_retried_later():
    clock = Clock()
    calls: list[int] = []

    def broken(r: SimpleNamespace) -> object:
        calls.append(r.id)
        raise OSError("artifact unreadable")

    pool = NetworkPool(broken, max_bytes=2**30, clock=clock)
    for _ in range(3):
        with pytest.raises(OSError, match="unreadable"):
            pool.get(row(1))
    assert calls == [1]  # not reloaded on every request
    assert "unreadable" in (pool.failure(1) or "")
    clock.now += 31
    with pytest.raises(OSError):
        pool.get(row(1))
    assert calls == [1, 1]


def test_the_estimate_before_a_load_follows_what_loaded_networks_measured():
    size = 4 * 2**20
    pool = NetworkPool(Loads(size=size), max_bytes=2**30)
    pool.get(row(1, elements=1000))
    assert pool._estimate(2000) == pytest.approx(2 * pool.status().nbytes, rel=1e-6)
