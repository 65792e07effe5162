"""Network build figures: Porto OSM import, and a 300k-segment synthetic city.

Baselines measured in the same run:
- import: one bare pyosmium pass over the same file with the same filters (the floor any importer pays);
- synthetic city: networkx building a directed grid graph with the same number of junctions (what a
  general-purpose graph library takes just to hold the topology, without geometry, features or turns).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import networkx as nx
import numpy as np
import osmium

from app.io.osm import read_osm, road_file_processor
from benchmarks.common import median_seconds, report, shared_data
from models.network.features import turn_features
from models.network.synthetic import synthetic_city


def bare_osmium_pass(path: Path) -> int:
    """The same filtered pyosmium pass the importer makes, touching every way node and nothing more."""
    count = 0
    for obj in road_file_processor(path):
        if isinstance(obj, osmium.osm.Way):
            count += sum(1 for _ in obj.nodes)
    return count


def porto_import(repeats: int) -> None:
    path = shared_data("porto/porto.osm.pbf")
    if path is None:
        print("\n## Porto import: skipped (../shared/data/porto/porto.osm.pbf not present)")
        return
    ours, (network, _) = median_seconds(lambda: read_osm(path), repeats)
    features_s, _ = median_seconds(lambda: turn_features(network), repeats)
    floor, _ = median_seconds(lambda: bare_osmium_pass(path), repeats)
    report(
        f"Porto OSM import (median of {repeats})",
        [
            ("segments / turns", f"{network.n_segments:,} / {network.n_turns:,}"),
            ("import to RoadNetwork", f"{ours * 1000:,.0f} ms"),
            ("turn features", f"{features_s * 1000:,.0f} ms"),
            ("baseline: bare pyosmium pass", f"{floor * 1000:,.0f} ms"),
            ("ratio import / bare pass", f"{ours / floor:.1f}x"),
        ],
    )


def synthetic_build(segments: int, repeats: int) -> None:
    built, (network, layout) = median_seconds(lambda: synthetic_city(segments, np.random.default_rng(0)), repeats)
    features_s, _ = median_seconds(lambda: turn_features(network), repeats)
    side = layout.grid_size
    baseline, _ = median_seconds(lambda: nx.DiGraph(nx.grid_2d_graph(side, side)), repeats)
    report(
        f"Synthetic city of {segments:,} segments (median of {repeats})",
        [
            ("segments / turns", f"{network.n_segments:,} / {network.n_turns:,}"),
            ("build (grid, ring, turns, SCC)", f"{built:,.2f} s"),
            ("turn features", f"{features_s:,.2f} s"),
            (f"baseline: networkx {side}x{side} directed grid", f"{baseline:,.2f} s"),
            ("ratio build / networkx grid", f"{built / baseline:.2f}x"),
        ],
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--segments", type=int, default=310_000)
    args = parser.parse_args(argv)
    porto_import(args.repeats)
    synthetic_build(args.segments, max(1, args.repeats // 2 + 1))


if __name__ == "__main__":
    main()
