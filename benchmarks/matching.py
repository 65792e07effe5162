"""Map-matching throughput on the 1,000 Porto taxi trips (goal: ≥ 30,000 points/s).

Baseline in the same run: snapping every point to its nearest segment piece with the same k-d tree (no HMM,
no routes) — the floor that any matcher built on this index pays.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import numpy as np

from app.io.osm import read_osm
from app.io.traces import read_traces
from app.matching import default_workers, match_traces
from benchmarks.common import report, shared_data
from models.evaluation.drivers import render_gps
from models.matching.hmm import MapMatcher, MatcherConfig
from models.matching.trace import Trace
from models.network.features import travel_time_s
from models.network.planning import RoutePlanner
from models.network.roads import RoadNetwork


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    osm, trips = shared_data("porto/porto.osm.pbf"), shared_data("porto/trips_2013-07-01.csv")
    if osm is None or trips is None:
        print("\n## Map matching: skipped (Porto shared data not present)")
        return
    network, _ = read_osm(osm)
    traces = [t for t in read_traces(trips, "porto").traces if t.n_points >= 2]
    points = sum(t.n_points for t in traces)
    matcher = MapMatcher(network)
    matcher.match(traces[0])  # compile
    ours, snap = [], []
    for _ in range(args.repeats):
        started = time.perf_counter()
        unbroken = sum(matcher.match(t).breaks == 0 for t in traces)
        ours.append(time.perf_counter() - started)
        started = time.perf_counter()
        for t in traces:
            matcher.index.tree.query(matcher.index.to_xy(t.points[:, :2]))
        snap.append(time.perf_counter() - started)
    workers = default_workers()
    parallel = []
    for _ in range(args.repeats):
        started = time.perf_counter()
        for _result in match_traces(network, traces, workers=workers):
            pass
        parallel.append(time.perf_counter() - started)
    median, floor, spread = float(np.median(ours)), float(np.median(snap)), float(np.median(parallel))
    report(
        f"Map matching: {len(traces):,} Porto trips, {points:,} points (median of {args.repeats})",
        [
            ("HMM matching, one process", f"{points / median:,.0f} points/s ({median:.1f} s)"),
            (
                f"HMM matching, {workers} processes (procab trips import)",
                f"{points / spread:,.0f} points/s ({spread:.1f} s, incl. starting the workers)",
            ),
            ("trips matched without a break", f"{unbroken:,}"),
            (
                "baseline: nearest-piece snapping",
                f"{points / floor:,.0f} points/s (ratio {median / floor:.0f}x slower)",
            ),
        ],
    )
    long_trace(network)


def long_trace(network: RoadNetwork, n_points: int = 100_000) -> None:
    """One 1 Hz drive of ``n_points`` on the network (routes chained end to start): time and peak memory of
    matching it, settling as it goes (the default) against holding every Viterbi layer to the end (the
    baseline, same run); the answers must be identical."""
    rng = np.random.default_rng(15)
    seconds = travel_time_s(network)
    planner = RoutePlanner(network, seconds[network.turn_targets])
    path = [int(rng.integers(network.n_segments))]
    while seconds[path].sum() < 1.2 * n_points:
        goal = int(rng.integers(network.n_segments))
        if goal != path[-1]:
            path.extend(int(s) for s in planner.route(path[-1], goal).segments[1:])
    trace = Trace("long", render_gps(network, np.array(path), rng, sigma_m=5.0, interval_s=1.0)[:n_points])
    figures = {}
    for name, config in (("settling", MatcherConfig()), ("whole", MatcherConfig(settle_after=10**9))):
        matcher = MapMatcher(network, config)
        started = time.perf_counter()
        result = matcher.match(trace)
        elapsed = time.perf_counter() - started
        tracemalloc.start()  # a second run for the memory: tracing slows allocation down
        matcher.match(trace)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        figures[name] = (elapsed, peak, result)
    same = all(
        np.array_equal(a.segments, b.segments)
        for a, b in zip(figures["settling"][2].pieces, figures["whole"][2].pieces, strict=True)
    )
    (t_settle, m_settle, _), (t_whole, m_whole, _) = figures["settling"], figures["whole"]
    report(
        f"Map matching one {trace.n_points:,}-point trace (1 Hz)",
        [
            ("settling as it goes (default)", f"{t_settle:.1f} s, peak {m_settle / 2**20:.0f} MB traced"),
            ("baseline: every layer to the end", f"{t_whole:.1f} s, peak {m_whole / 2**20:.0f} MB traced"),
            ("memory ratio", f"{m_whole / max(m_settle, 1):.1f}x less; identical answer: {same}"),
        ],
    )


if __name__ == "__main__":
    main()
