"""Map matching many traces at once, over worker processes (one per core by default).

Batch imports are embarrassingly parallel: each trace is matched on its own. The workers are forked from
this process, so they share its network arrays and its ``MapMatcher`` (geometry index; each worker's search
workspaces become its own on first write) copy-on-write instead of receiving them, and match a chunk of
traces at a time.
Results come back in input order.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor

from models.matching.hmm import MapMatcher, MatcherConfig, MatchResult
from models.matching.trace import Trace
from models.network.roads import RoadNetwork

_shared: MapMatcher | None = None  # set in the parent just before forking: every worker inherits it


def _match_one(trace: Trace) -> MatchResult:
    assert _shared is not None
    return _shared.match(trace)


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
    """Match every trace, in order; ``workers`` processes (default: one per core; 1 = in this process).

    The matcher (geometry index, workspaces) is built once here and its compiled kernels loaded by matching
    the first trace here; forked workers inherit both, so a worker starts matching at once — building a
    matcher per worker would cost each of them as much as matching a few hundred trips."""
    traces = list(traces)
    workers = default_workers() if workers is None else workers
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    matcher = MapMatcher(network, config)
    if workers == 1 or len(traces) < 2 * chunk or "fork" not in multiprocessing.get_all_start_methods():
        for trace in traces:
            yield matcher.match(trace)
        return
    yield matcher.match(traces[0])
    global _shared
    _shared = matcher
    try:
        context = multiprocessing.get_context("fork")
        with ProcessPoolExecutor(workers, mp_context=context) as pool:
            yield from pool.map(_match_one, traces[1:], chunksize=chunk)
    finally:
        _shared = None
