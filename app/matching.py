"""Map matching many traces at once, over worker processes (one per core by default).

Batch imports are embarrassingly parallel: each trace is matched on its own. The workers are forked from
this process, so they share its network arrays copy-on-write instead of receiving them; each builds its
own ``MapMatcher`` once (geometry index and search workspaces) and matches a chunk of traces at a time.
Results come back in input order.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor

from models.matching import MapMatcher, MatcherConfig, MatchResult
from models.network import RoadNetwork
from models.trace import Trace

_worker_matcher: MapMatcher | None = None
_shared: tuple[RoadNetwork, MatcherConfig | None] | None = None


def _start_worker() -> None:
    global _worker_matcher
    assert _shared is not None
    _worker_matcher = MapMatcher(*_shared)


def _match_one(trace: Trace) -> MatchResult:
    assert _worker_matcher is not None
    return _worker_matcher.match(trace)


def default_workers() -> int:
    """The cores this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def match_traces(
    network: RoadNetwork,
    traces: Iterable[Trace],
    *,
    workers: int | None = None,
    config: MatcherConfig | None = None,
    chunk: int = 8,
) -> Iterator[MatchResult]:
    """Match every trace, in order; ``workers`` processes (default: one per core; 1 = in this process)."""
    traces = list(traces)
    workers = default_workers() if workers is None else workers
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    if workers == 1 or len(traces) < 2 * chunk or "fork" not in multiprocessing.get_all_start_methods():
        matcher = MapMatcher(network, config)
        for trace in traces:
            yield matcher.match(trace)
        return
    global _shared
    _shared = (network, config)
    try:
        context = multiprocessing.get_context("fork")
        with ProcessPoolExecutor(workers, mp_context=context, initializer=_start_worker) as pool:
            yield from pool.map(_match_one, traces, chunksize=chunk)
    finally:
        _shared = None
