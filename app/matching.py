"""Map matching many traces at once, over worker processes (one per core by default), and what of a match is
stored for training (``trips_to_store``).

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

from app.db import queries
from app.io.traces import PIECE
from models.matching.hmm import MapMatcher, MatcherConfig, MatchResult
from models.matching.trace import Trace
from models.network.roads import RoadNetwork

#: a piece of a broken trace is stored for route learning when its path has this many segments (two decisions)
MIN_PIECE_SEGMENTS = 3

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


def trips_to_store(
    trace: Trace, matched: MatchResult, *, user: str, external_id: str, source: str, kind: str
) -> list[queries.NewTrip]:
    """What training keeps of a matched trace: its longest piece as the trip (of ``kind``, with every raw point),
    and, where the trace broke, each other piece of at least
    ``MIN_PIECE_SEGMENTS`` segments as a piece (its ends are not an origin and a destination) with the raw points
    it explains, named ``EXTERNAL_ID#k`` (its position among the pieces, from 1)."""
    if not matched.pieces:
        return []
    share = round(float(matched.matched_share), 4)

    def raw(first: int, last: int) -> list[list[float | None]]:
        return [[float(x), float(y), None if t != t else float(t)] for x, y, t in trace.points[first : last + 1]]

    longest = max(range(len(matched.pieces)), key=lambda k: matched.pieces[k].point_indices.shape[0])
    out = [
        queries.NewTrip(
            user=user,
            external_id=external_id,
            source=source,
            points=raw(0, trace.n_points - 1),
            segment_path=[int(s) for s in matched.segments],
            matched_share=share,
            breaks=matched.breaks,
            kind=kind,
        )
    ]
    for k, piece in enumerate(matched.pieces):
        if k == longest or piece.segments.shape[0] < MIN_PIECE_SEGMENTS:
            continue
        out.append(
            queries.NewTrip(
                user=user,
                external_id=f"{external_id}#{k + 1}",
                source=source,
                points=raw(int(piece.point_indices[0]), int(piece.point_indices[-1])),
                segment_path=[int(s) for s in piece.segments],
                matched_share=share,
                breaks=0,
                kind=PIECE,
            )
        )
    return out
