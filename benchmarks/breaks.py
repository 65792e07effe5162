"""Where map matching breaks a trace, and what it keeps: ``python -m benchmarks.breaks [--drives N] [--before REV]``.

- Synthetic 1 Hz drives (``models.evaluation.stops``): stops of 5, 15 and 45 minutes on the road (the default
  city) and in a car park off the map (400 m blocks), and lanes off the map of 30–60 fixes out and back; per
  case, breaks per drive and the share of the true path that the longest piece (what a trip stores) and all
  pieces recover.
- Porto's 1,000 taxi trips (a fix every 15 s) and San Francisco's whole occupied trips (a fix a minute): breaks
  per 100 trips and the matched share of their points.

Each row beside the same matcher with stops and rejoining off (``stop_after_s`` infinite, ``max_held_points``
equal to ``max_outlier_run``: the baseline of the same run) and, with ``--before REV``, beside the matcher of
that revision (``models/matching/hmm.py`` as it was, on today's kernels).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import types
from collections.abc import Callable
from typing import Any

import numpy as np

from benchmarks.common import REPO, report, shared_data
from models.evaluation.metrics import route_match
from models.evaluation.stops import Detour, Stop, drive_with_stops, drives_without_u_turns
from models.matching.hmm import MapMatcher, MatcherConfig
from models.matching.trace import Trace
from models.network.roads import RoadNetwork
from models.network.synthetic import synthetic_city

CASES: list[tuple[str, str, dict[str, Any]]] = [
    *[(f"stop {m} min on the road", "dense", {"stops": (Stop(m),)}) for m in (5, 15, 45)],
    *[(f"stop {m} min in a car park", "sparse", {"stops": (Stop(m, wander_m=100.0),)}) for m in (5, 15, 45)],
    *[(f"{n} fixes off the map", "sparse", {"detours": (Detour(n),)}) for n in (30, 45, 60)],
]

Matcher = Callable[[RoadNetwork], Any]


def _at_revision(rev: str) -> Matcher:
    """``MapMatcher`` of ``models/matching/hmm.py`` at ``rev`` (importing today's other modules)."""
    source = subprocess.check_output(["git", "show", f"{rev}:models/matching/hmm.py"], cwd=REPO, text=True)
    module = types.ModuleType(f"hmm_at_{rev}")
    sys.modules[module.__name__] = module  # dataclasses look their module up
    exec(compile(source, f"{rev}:models/matching/hmm.py", "exec"), module.__dict__)
    return module.MapMatcher  # type: ignore[no-any-return]


def _without_stops(network: RoadNetwork) -> MapMatcher:
    default = MatcherConfig()
    return MapMatcher(network, MatcherConfig(stop_after_s=float("inf"), max_held_points=default.max_outlier_run))


def synthetic(matchers: dict[str, Matcher], drives: int) -> list[tuple[str, str]]:
    towns = {name: synthetic_city(2500, np.random.default_rng(41), block_m=b)[0]
             for name, b in (("dense", 110.0), ("sparse", 400.0))}  # fmt: skip
    built = {(town, label): make(network) for town, network in towns.items() for label, make in matchers.items()}
    rows = []
    for k, (title, town, events) in enumerate(CASES):
        network = towns[town]
        rng = np.random.default_rng(1000 + k)
        paths = drives_without_u_turns(network, drives, rng)
        traces = [(path, drive_with_stops(network, path, rng, **events)) for path in paths]
        cells = []
        for label in matchers:
            matcher = built[(town, label)]
            breaks, longest, every = [], [], []
            for path, points in traces:
                result = matcher.match(Trace("drive", points))
                breaks.append(result.breaks)
                longest.append(route_match(network.length_m, path, result.segments))
                joined = np.concatenate([piece.segments for piece in result.pieces]) if result.pieces else []
                every.append(route_match(network.length_m, path, np.asarray(joined, dtype=np.int64)))
            cells.append(f"{label} {np.mean(breaks):.2f} breaks, {np.mean(longest):.3f} / {np.mean(every):.3f}")
        rows.append((f"{title} ({len(traces)} drives)", " · ".join(cells)))
    return rows


def _longest_span(result: Any, n_points: int) -> int:
    """How many of the trace's points the longest piece accounts for: from its first point up to the next
    piece's first (or the trace's end) — the points it stood still at included."""
    starts = sorted(int(p.point_indices[0]) for p in result.pieces if p.point_indices.shape[0])
    return max((b - a for a, b in zip(starts, [*starts[1:], n_points], strict=True)), default=0) if starts else 0


def real(matchers: dict[str, Matcher]) -> list[tuple[str, str]]:
    from app.io.osm import read_osm
    from app.io.traces import read_traces

    rows = []
    for city, osm, trips, fmt in (("Porto", "porto/porto.osm.pbf", "porto/trips_2013-07-01.csv", "porto"),
                                  ("San Francisco", "sf/sf_mission.osm.gz",
                                   "sf/cabspotting_trips_2008-05-17_06-02.csv.gz", "csv")):  # fmt: skip
        osm_path, trips_path = shared_data(osm), shared_data(trips)
        if osm_path is None or trips_path is None:
            rows.append((city, "skipped (shared data not present)"))
            continue
        network, _ = read_osm(osm_path)
        traces = [t for t in read_traces(trips_path, fmt).traces if t.n_points >= 2]
        cells = []
        for label, make in matchers.items():
            matcher = make(network)
            results = [matcher.match(t) for t in traces]
            breaks = 100.0 * sum(r.breaks for r in results) / len(results)
            share = np.mean([r.matched_share for r in results])
            stored = np.mean([_longest_span(r, t.n_points) / t.n_points for r, t in zip(results, traces, strict=True)])
            cells.append(f"{label} {breaks:.1f} breaks/100, matched {share:.3f}, longest piece {stored:.3f}")
        rows.append((f"{city} ({len(traces):,} trips)", " · ".join(cells)))
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--drives", type=int, default=12, help="synthetic drives per case")
    parser.add_argument("--before", default=None, help="also the matcher of this git revision")
    parser.add_argument("--no-real", action="store_true", help="synthetic drives only")
    args = parser.parse_args(argv)
    matchers: dict[str, Matcher] = {"now": MapMatcher, "stops off": _without_stops}
    if args.before:
        matchers[args.before] = _at_revision(args.before)
    report(
        "Breaks through stops and off-map stretches, 1 Hz synthetic drives (mean breaks per drive, recall of the "
        "longest piece / of all pieces)",
        synthetic(matchers, args.drives),
    )
    if not args.no_real:
        report(
            "Breaks on real trips (per 100 trips; matched share of points; share of the points the longest piece "
            "accounts for)",
            real(matchers),
        )


if __name__ == "__main__":
    main()
