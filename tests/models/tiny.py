"""Tiny road networks written out by hand, in metres around a fixed point, for exact checks."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from models.network.geo import offset_lonlat
from models.network.roads import (
    ROAD_CLASS_INDEX,
    BuildReport,
    RoadNetwork,
    TurnRestriction,
    UTurnPolicy,
    build_road_network,
)

ORIGIN = (-8.61, 41.15)


def network_from_links(
    nodes: dict[str, tuple[float, float]],
    links: Sequence[tuple[str, str] | tuple[str, str, dict]],
    *,
    restrictions: Iterable[tuple[int, str, int, str]] = (),
    u_turns: UTurnPolicy = "all",
    driving_side: str = "right",
) -> tuple[RoadNetwork, BuildReport, dict[tuple[str, str], int]]:
    """A network from named nodes at (east_m, north_m) and directed links ``(from, to[, attributes])``.

    Link ``i`` gets way id ``i + 1`` unless its attributes say ``way``; attributes may also give ``cls``,
    ``maxspeed``, ``lanes``, ``control`` and ``oneway``. Returns the network, its build report and the
    segment index of each (from, to) pair.
    """
    names = list(nodes)
    index = {name: i for i, name in enumerate(names)}
    east = np.array([nodes[n][0] for n in names])
    north = np.array([nodes[n][1] for n in names])
    lon, lat = offset_lonlat(*ORIGIN, east, north)
    starts, ends, geometry, classes, speeds, lanes, ways, controls, oneways = ([] for _ in range(9))
    for i, link in enumerate(links):
        a, b = link[0], link[1]
        attributes = link[2] if len(link) > 2 else {}  # type: ignore[misc]
        starts.append(index[a])
        ends.append(index[b])
        geometry += [(lon[index[a]], lat[index[a]]), (lon[index[b]], lat[index[b]])]
        classes.append(ROAD_CLASS_INDEX[attributes.get("cls", "residential")])
        speeds.append(attributes.get("maxspeed", np.nan))
        lanes.append(attributes.get("lanes", 0))
        ways.append(attributes.get("way", i + 1))
        controls.append(attributes.get("control", 0))
        oneways.append(attributes.get("oneway", False))
    network, report = build_road_network(
        node_lonlat=np.stack([lon, lat], axis=1),
        node_ids=np.arange(1, len(names) + 1),
        segment_start_node=np.array(starts),
        segment_end_node=np.array(ends),
        geometry_offsets=np.arange(0, 2 * len(links) + 1, 2),
        geometry_lonlat=np.array(geometry),
        road_class=np.array(classes),
        maxspeed_kmh=np.array(speeds, dtype=float),
        lanes=np.array(lanes),
        way_id=np.array(ways),
        oneway=np.array(oneways, dtype=bool),
        roundabout=np.zeros(len(links), dtype=bool),
        end_control=np.array(controls),
        restrictions=[TurnRestriction(f, index[v], t, k) for f, v, t, k in restrictions],  # type: ignore[arg-type]
        u_turns=u_turns,
        driving_side=driving_side,  # type: ignore[arg-type]
    )
    segment_of = {(link[0], link[1]): i for i, link in enumerate(links)}
    return network, report, segment_of


def two_way(a: str, b: str, **attributes: object) -> list[tuple[str, str, dict]]:
    """Both directions of a street, sharing one way id when ``way`` is given."""
    return [(a, b, dict(attributes)), (b, a, dict(attributes))]
