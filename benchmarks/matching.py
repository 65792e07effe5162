"""Map-matching throughput on the 1,000 Porto taxi trips (goal: ≥ 30,000 points/s).

Baseline in the same run: snapping every point to its nearest segment piece with the same k-d tree (no HMM,
no routes) — the floor that any matcher built on this index pays.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from app.io.osm import read_osm
from app.io.traces import read_traces
from app.matching import default_workers, match_traces
from benchmarks.common import report, shared_data
from models.matching import MapMatcher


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


if __name__ == "__main__":
    main()
