"""A seeded synthetic city: the embedded demo network and the scale test bed.

The city is a perturbed street grid: residential blocks (a share of them one-way, alternating direction),
tertiary streets every few blocks and along the edge, two-way primary/secondary arterials with traffic
signals where they cross, stop and give-way signs where local streets meet them, a few living streets and
service lanes, and some missing street links. Around it runs a motorway ring (two one-way carriageways)
joined to each arterial by a trunk spur with on- and off-ramps. Coordinates are real [lon, lat] around any
centre. Everything is vectorised: 300,000 segments take seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from models.network.geo import offset_lonlat
from models.network.roads import (
    CONTROL_GIVE_WAY,
    CONTROL_SIGNALS,
    CONTROL_STOP,
    ROAD_CLASS_INDEX,
    ComponentReport,
    DrivingSide,
    RoadNetwork,
    UTurnPolicy,
    build_road_network,
    largest_strong_component,
)

DEFAULT_CENTRE = (-8.6110, 41.1496)  # lon, lat: Porto's Avenida dos Aliados

# Street ranks decide junction control: a lower-ranked approach yields to a higher-ranked street.
_LOCAL, _COLLECTOR, _ARTERIAL = 1, 2, 3


@dataclass(frozen=True)
class CityLayout:
    """The parameters a synthetic city was drawn with (for reports)."""

    grid_size: int
    block_m: float
    arterial_every: int
    ring_nodes: int
    interchanges: int
    component: ComponentReport


class _Streets:
    """Undirected street links being assembled, in metres, before they become directed segments."""

    def __init__(self) -> None:
        self.a: list[NDArray[np.int64]] = []
        self.b: list[NDArray[np.int64]] = []
        self.cls: list[NDArray[np.int64]] = []
        self.way: list[NDArray[np.int64]] = []
        self.direction: list[NDArray[np.int64]] = []  # +1 a→b only, -1 b→a only, 0 both
        self.speed: list[NDArray[np.float64]] = []
        self.lanes: list[NDArray[np.int64]] = []
        self.rank: list[NDArray[np.int64]] = []

    def add(
        self,
        a: ArrayLike,
        b: ArrayLike,
        cls: ArrayLike,
        way: ArrayLike,
        direction: ArrayLike,
        speed: ArrayLike,
        lanes: ArrayLike,
        rank: ArrayLike,
    ) -> None:
        size = np.broadcast(a, b).size
        for store, value in (
            (self.a, a),
            (self.b, b),
            (self.cls, cls),
            (self.way, way),
            (self.direction, direction),
            (self.speed, speed),
            (self.lanes, lanes),
            (self.rank, rank),
        ):
            store.append(np.broadcast_to(np.asarray(value), (size,)).copy())

    def arrays(self) -> dict[str, NDArray]:
        return {
            name: np.concatenate(getattr(self, name))
            for name in ("a", "b", "cls", "way", "direction", "speed", "lanes", "rank")
        }


SIZE_TOLERANCE = 0.05  # a city's segment count lands within this share of the one asked for


def synthetic_city(
    n_segments: int,
    rng: np.random.Generator,
    *,
    centre: tuple[float, float] = DEFAULT_CENTRE,
    block_m: float = 110.0,
    oneway_share: float = 0.35,
    u_turns: UTurnPolicy = "all",
    driving_side: DrivingSide = "right",
) -> tuple[RoadNetwork, CityLayout]:
    """Draw a city with about ``n_segments`` directed segments and return it with its layout.

    The count lands within ``SIZE_TOLERANCE`` of ``n_segments`` where the grid allows (the ring and its
    ramps make tiny cities coarse). The result is the largest strongly connected component, so every
    segment reaches every other. The same generator state gives the same city, byte for byte.
    """
    if n_segments < 100:
        raise ValueError("a synthetic city needs at least 100 segments")
    if not 0.0 <= oneway_share <= 1.0:
        raise ValueError("oneway_share must lie in [0, 1]")
    seed = int(rng.integers(2**63))
    # A grid of g×g junctions has 2g(g-1) street links; each is two segments unless one-way.
    per_link = 2.0 - 0.8 * oneway_share  # about 80 % of links are local, and a share of those one-way
    grid = max(4, round(0.5 + math.sqrt(n_segments / (2.0 * per_link))))
    best: tuple[RoadNetwork, CityLayout] | None = None
    tried: set[int] = set()
    while grid not in tried:
        tried.add(grid)
        city = _draw_city(grid, np.random.default_rng(seed), centre, block_m, oneway_share, u_turns, driving_side)
        error = city[0].n_segments / n_segments - 1.0
        if best is None or abs(error) < abs(best[0].n_segments / n_segments - 1.0):
            best = city
        if abs(error) <= SIZE_TOLERANCE:
            break
        grid = max(4, round(grid * math.sqrt(n_segments / city[0].n_segments)))
    assert best is not None
    return best


def _draw_city(
    grid: int,
    rng: np.random.Generator,
    centre: tuple[float, float],
    block_m: float,
    oneway_share: float,
    u_turns: UTurnPolicy,
    driving_side: DrivingSide,
) -> tuple[RoadNetwork, CityLayout]:
    """The city: a street grid with arterials, a motorway ring around it and an interchange at each arterial's
    ends (the random draws in that order, so a seed gives one city)."""
    arterial_every = 8 if grid >= 40 else 4
    streets = _Streets()
    node_xy, arterial = _street_grid(grid, rng, block_m, oneway_share, arterial_every, streets)
    ring = _motorway_ring(grid, rng, block_m, node_xy, streets, next_node=grid * grid, next_way=1 + 2 * grid)
    interchanges = _interchanges(grid, rng, block_m, arterial, node_xy, streets, ring)
    network, layout_component = _assemble(streets.arrays(), np.concatenate(node_xy), centre, rng, u_turns, driving_side)
    layout = CityLayout(
        grid_size=grid,
        block_m=block_m,
        arterial_every=arterial_every,
        ring_nodes=2 * ring.count,
        interchanges=interchanges,
        component=layout_component,
    )
    return network, layout


def _street_grid(
    grid: int,
    rng: np.random.Generator,
    block_m: float,
    oneway_share: float,
    arterial_every: int,
    streets: _Streets,
) -> tuple[list[NDArray[np.float64]], NDArray[np.bool_]]:
    """Junctions on a perturbed grid (metres east/north of the centre) and its streets into ``streets``: locals,
    collectors and arterials with posted speeds and lanes that vary street by street, some one-way, a few links
    missing. Returns the junctions' positions and which grid lines are arterials."""
    half = (grid - 1) / 2.0
    ii, jj = np.meshgrid(np.arange(grid), np.arange(grid), indexing="ij")
    east = (jj.ravel() - half) * block_m + rng.normal(0.0, 0.1 * block_m, grid * grid)
    north = (ii.ravel() - half) * block_m + rng.normal(0.0, 0.1 * block_m, grid * grid)
    node_xy = [np.stack([east, north], axis=1)]

    line = np.arange(grid)
    line_rank = np.full(grid, _LOCAL)
    line_rank[(line % arterial_every == 0) | (line == grid - 1)] = _COLLECTOR
    arterial = line % arterial_every == arterial_every // 2
    line_rank[arterial] = _ARTERIAL
    line_class = np.where(line_rank == _LOCAL, ROAD_CLASS_INDEX["residential"], ROAD_CLASS_INDEX["tertiary"])
    primary = arterial & ((line // arterial_every) % 2 == 0)
    line_class[arterial] = ROAD_CLASS_INDEX["secondary"]
    line_class[primary] = ROAD_CLASS_INDEX["primary"]
    # Posted speeds and lanes vary street by street within a class, as they do in real cities.
    line_speed = np.select(
        [primary, arterial, line_rank == _COLLECTOR],
        [
            rng.choice([50.0, 60.0, 70.0], grid),
            rng.choice([40.0, 50.0, 60.0], grid),
            rng.choice([40.0, 50.0, np.nan], grid),
        ],
        default=rng.choice([30.0, np.nan, 20.0], grid, p=[0.5, 0.4, 0.1]),
    )
    line_lanes = np.where(primary, 2, np.where(arterial, rng.choice([1, 2], grid), 1))
    line_oneway = (line_rank == _LOCAL) & (rng.random(grid) < oneway_share)
    line_direction = np.where(line_oneway, np.where(line % 2 == 0, 1, -1), 0)

    for axis in (0, 1):  # 0: east-west streets (rows), 1: north-south streets (columns)
        street_grid, step_grid = np.meshgrid(line, np.arange(grid - 1), indexing="ij")
        street, step = street_grid.ravel(), step_grid.ravel()
        if axis == 0:
            a, b = street * grid + step, street * grid + step + 1
        else:
            a, b = step * grid + street, (step + 1) * grid + street
        cls = line_class[street].copy()
        local = line_rank[street] == _LOCAL
        draw = rng.random(street.shape[0])
        cls[local & (draw < 0.03)] = ROAD_CLASS_INDEX["living_street"]
        cls[local & (draw >= 0.03) & (draw < 0.07)] = ROAD_CLASS_INDEX["service"]
        keep = ~(local & (draw >= 0.07) & (draw < 0.10))  # a few missing links make the grid irregular
        streets.add(
            a[keep],
            b[keep],
            cls[keep],
            (1 + axis * grid + street)[keep],
            line_direction[street][keep],
            line_speed[street][keep],
            line_lanes[street][keep],
            line_rank[street][keep],
        )
    return node_xy, arterial


@dataclass
class _Ring:
    """The motorway ring as drawn: its carriageways' junctions, its half-width, and the next free node and way ids."""

    ids: list[NDArray[np.int64]]
    count: int
    half: float
    next_node: int
    next_way: int


def _motorway_ring(
    grid: int,
    rng: np.random.Generator,
    block_m: float,
    node_xy: list[NDArray[np.float64]],
    streets: _Streets,
    *,
    next_node: int,
    next_way: int,
) -> _Ring:
    """An octagon around the grid: two one-way carriageways (the outer clockwise, the inner counter-clockwise)."""
    side = (grid - 1) * block_m
    ring_half = side / 2.0 + max(400.0, 3 * block_m)
    corner = 0.3 * ring_half
    octagon = np.array(
        [
            (ring_half - corner, -ring_half),
            (ring_half, -ring_half + corner),
            (ring_half, ring_half - corner),
            (ring_half - corner, ring_half),
            (-ring_half + corner, ring_half),
            (-ring_half, ring_half - corner),
            (-ring_half, -ring_half + corner),
            (-ring_half + corner, -ring_half),
        ]
    )  # counter-clockwise
    perimeter = np.linalg.norm(np.roll(octagon, -1, axis=0) - octagon, axis=1)
    ring_count = max(16, int(perimeter.sum() / 600.0))
    along = np.linspace(0.0, perimeter.sum(), ring_count, endpoint=False)
    corner_at = np.concatenate([[0.0], np.cumsum(perimeter)])
    piece = np.searchsorted(corner_at, along, side="right") - 1
    frac = (along - corner_at[piece]) / perimeter[piece]
    centreline = octagon[piece] + frac[:, None] * (np.roll(octagon, -1, axis=0)[piece] - octagon[piece])
    outward = centreline / np.linalg.norm(centreline, axis=1, keepdims=True)
    motorway_lanes = 3 if grid >= 60 else 2
    ring_ids = []
    for offset, direction in ((+12.0, -1), (-12.0, +1)):  # outer carriageway clockwise, inner counter-clockwise
        ids = next_node + np.arange(ring_count)
        next_node += ring_count
        node_xy.append(centreline + offset * outward)
        streets.add(
            ids,
            np.roll(ids, -1),
            ROAD_CLASS_INDEX["motorway"],
            next_way,
            direction,
            rng.choice([100.0, 120.0], ring_count),
            motorway_lanes,
            _ARTERIAL,
        )
        next_way += 1
        ring_ids.append(ids)
    return _Ring(ring_ids, ring_count, ring_half, next_node, next_way)


def _interchanges(
    grid: int,
    rng: np.random.Generator,
    block_m: float,
    arterial: NDArray[np.bool_],
    node_xy: list[NDArray[np.float64]],
    streets: _Streets,
    ring: _Ring,
) -> int:
    """A trunk spur from each arterial's ends to an interchange, joined to both carriageways by ramps; returns
    how many."""
    side = (grid - 1) * block_m
    next_node, next_way = ring.next_node, ring.next_way
    ends = []
    for index in np.nonzero(arterial)[0]:
        ends += [
            (index * grid, (-1.0, 0.0)),
            (index * grid + grid - 1, (1.0, 0.0)),
            (index, (0.0, -1.0)),
            ((grid - 1) * grid + index, (0.0, 1.0)),
        ]
    all_xy = np.concatenate(node_xy)
    for boundary, (dx, dy) in ends:
        interchange = next_node
        next_node += 1
        position = all_xy[boundary] + np.array([dx, dy]) * (ring.half - side / 2.0 - 100.0)
        node_xy.append(position[None, :])
        streets.add(
            boundary,
            interchange,
            ROAD_CLASS_INDEX["trunk"],
            next_way,
            0,
            rng.choice([70.0, 80.0, 90.0, 100.0]),
            2,
            _ARTERIAL,
        )
        next_way += 1
        for carriageway in ring.ids:
            nearest = carriageway[np.argmin(np.linalg.norm(all_xy[carriageway] - position, axis=1))]
            for ramp_start, ramp_end in ((interchange, nearest), (nearest, interchange)):
                streets.add(
                    ramp_start,
                    ramp_end,
                    ROAD_CLASS_INDEX["motorway_link"],
                    next_way,
                    1,
                    rng.choice([40.0, 60.0]),
                    1,
                    _ARTERIAL,
                )
                next_way += 1
    return len(ends)


def _assemble(
    links: dict[str, NDArray],
    node_xy: NDArray[np.float64],
    centre: tuple[float, float],
    rng: np.random.Generator,
    u_turns: UTurnPolicy,
    driving_side: DrivingSide,
) -> tuple[RoadNetwork, ComponentReport]:
    """Directed segments from undirected links, junction control, bent geometry, then the turn graph."""
    a, b, direction = links["a"], links["b"], links["direction"]
    forward = direction >= 0
    backward = direction <= 0
    link_of = np.concatenate([np.nonzero(forward)[0], np.nonzero(backward)[0]])
    reverse = np.concatenate([np.zeros(int(forward.sum()), bool), np.ones(int(backward.sum()), bool)])
    order = np.argsort(link_of, kind="stable")  # keep both directions of a link next to each other
    link_of, reverse = link_of[order], reverse[order]
    start = np.where(reverse, b[link_of], a[link_of])
    end = np.where(reverse, a[link_of], b[link_of])

    # Junction control: the highest and the approach's street rank at each segment's end node.
    rank = links["rank"][link_of]
    n_nodes = node_xy.shape[0]
    top_rank = np.zeros(n_nodes, dtype=np.int64)
    np.maximum.at(top_rank, end, rank)
    approach_count = np.bincount(end, minlength=n_nodes)
    busy = (top_rank[end] == _ARTERIAL) & (rank >= _COLLECTOR)
    control = np.zeros(start.shape[0], dtype=np.uint8)
    control[busy & (approach_count[end] >= 3)] = CONTROL_SIGNALS
    control[(rank == _LOCAL) & (top_rank[end] == _ARTERIAL)] = CONTROL_STOP
    control[(rank == _LOCAL) & (top_rank[end] == _COLLECTOR)] = CONTROL_GIVE_WAY
    on_motorway = np.isin(links["cls"][link_of], [ROAD_CLASS_INDEX["motorway"], ROAD_CLASS_INDEX["motorway_link"]])
    control[on_motorway] = 0

    # Geometry: start, a bent midpoint shared by both directions of a link, end.
    n_links = a.shape[0]
    chord = node_xy[b] - node_xy[a]
    length = np.maximum(np.hypot(chord[:, 0], chord[:, 1]), 1e-6)
    normal = np.stack([-chord[:, 1], chord[:, 0]], axis=1) / length[:, None]
    bend = rng.normal(0.0, 0.03, size=(n_links, 1)) * length[:, None] * normal
    midpoint = (node_xy[a] + node_xy[b]) / 2.0 + bend
    points = np.stack([node_xy[start], midpoint[link_of], node_xy[end]], axis=1).reshape(-1, 2)
    lon, lat = offset_lonlat(centre[0], centre[1], points[:, 0], points[:, 1])
    node_lon, node_lat = offset_lonlat(centre[0], centre[1], node_xy[:, 0], node_xy[:, 1])

    network, _ = build_road_network(
        node_lonlat=np.stack([node_lon, node_lat], axis=1),
        node_ids=np.arange(1, n_nodes + 1, dtype=np.int64),
        segment_start_node=start,
        segment_end_node=end,
        geometry_offsets=np.arange(0, 3 * start.shape[0] + 1, 3, dtype=np.int64),
        geometry_lonlat=np.stack([lon, lat], axis=1),
        road_class=links["cls"][link_of],
        maxspeed_kmh=links["speed"][link_of],
        lanes=links["lanes"][link_of],
        way_id=links["way"][link_of],
        oneway=direction[link_of] != 0,
        roundabout=np.zeros(start.shape[0], dtype=bool),
        end_control=control,
        u_turns=u_turns,
        driving_side=driving_side,
    )
    return largest_strong_component(network)
