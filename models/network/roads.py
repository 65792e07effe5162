"""The road network as the model sees it: directed road segments (states) and turns between them (actions).

A *segment* is a directed stretch of road between two junctions (or a junction and a dead end); a *turn*
goes from segment ``s`` (ending at node ``v``) into a segment ``t`` starting at ``v``. Turns are stored as
CSR successor lists: the turns out of ``s`` are ``turn_targets[turn_offsets[s]:turn_offsets[s + 1]]``, and
turn ids are positions in that array, so per-turn arrays (features, rewards) align with ``turn_targets``.

Every array is read-only; a network never changes after it is built, and its ``version`` (a content hash
of all arrays and the driving side) identifies it wherever trips or weights refer to it.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import dataclass, fields
from functools import cached_property
from typing import Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import connected_components

from models.errors import EmptyNetworkError, NetworkError
from models.network.geo import haversine_m, initial_bearing_deg, signed_turn_deg

#: Road classes (OSM ``highway`` values that cars may use); ``road_class`` stores an index into this tuple.
ROAD_CLASSES: tuple[str, ...] = (
    "motorway",
    "motorway_link",
    "trunk",
    "trunk_link",
    "primary",
    "primary_link",
    "secondary",
    "secondary_link",
    "tertiary",
    "tertiary_link",
    "unclassified",
    "residential",
    "living_street",
    "service",
    "road",
)
ROAD_CLASS_INDEX: dict[str, int] = {name: i for i, name in enumerate(ROAD_CLASSES)}

#: Bits of ``end_control``: how the junction at a segment's end is controlled for traffic on that segment.
CONTROL_SIGNALS = 1
CONTROL_STOP = 2
CONTROL_GIVE_WAY = 4

#: A turn whose heading changes by more than this (degrees) counts as a U-turn.
U_TURN_MIN_DEG = 170.0
#: Headings at a segment's ends are taken over this much of its geometry, to ignore tiny kinks at junctions.
BEARING_REACH_M = 20.0

UTurnPolicy = Literal["all", "dead_ends", "none"]
DrivingSide = Literal["right", "left"]
Components = Literal["strong", "weak", "all"]

_INT32_MAX = np.iinfo(np.int32).max


@dataclass(frozen=True)
class TurnRestriction:
    """A turn restriction at a junction node: ``kind='no'`` forbids from→to, ``kind='only'`` forbids the rest."""

    from_way: int
    via_node: int  # node index in the network being built
    to_way: int
    kind: Literal["no", "only"]


@dataclass(frozen=True)
class BuildReport:
    """What building the turn graph did."""

    turns: int
    u_turns_dropped: int
    restrictions_applied: int
    restrictions_unmatched: int
    turns_restricted: int


@dataclass(frozen=True)
class ComponentReport:
    """What keeping the largest strongly connected component dropped."""

    components: int
    segments_kept: int
    segments_dropped: int
    km_kept: float
    km_dropped: float
    turns_dropped: int
    kept: str = "strong"  # which part was kept (``COMPONENTS``)


def _readonly(array: NDArray) -> NDArray:
    array = np.ascontiguousarray(array)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class RoadNetwork:
    """Directed road segments with attributes and the turns between them. Build with ``build_road_network``.

    Shapes: ``n`` nodes, ``m`` segments, ``p`` geometry points, ``k`` turns.
    """

    node_lonlat: NDArray[np.float64]  # (n, 2) [lon, lat] of junctions and dead ends
    node_ids: NDArray[np.int64]  # (n,) external ids (OSM node ids, or synthetic)
    segment_start_node: NDArray[np.int32]  # (m,) node index where the segment starts
    segment_end_node: NDArray[np.int32]  # (m,) node index where it ends
    geometry_offsets: NDArray[np.int64]  # (m + 1,) points of segment s: geometry_lonlat[off[s]:off[s+1]]
    geometry_lonlat: NDArray[np.float64]  # (p, 2) polyline points, in driving direction
    length_m: NDArray[np.float64]  # (m,) metres along the geometry
    road_class: NDArray[np.int8]  # (m,) index into ROAD_CLASSES
    maxspeed_kmh: NDArray[np.float64]  # (m,) posted speed for this direction; NaN when unknown
    lanes: NDArray[np.int8]  # (m,) lanes in this direction; 0 when unknown
    way_id: NDArray[np.int64]  # (m,) source way id (OSM way, or synthetic street id)
    oneway: NDArray[np.bool_]  # (m,) the road is one-way (no twin in the other direction)
    roundabout: NDArray[np.bool_]  # (m,) part of a roundabout
    end_control: NDArray[np.uint8]  # (m,) CONTROL_* bits of the junction at the segment's end
    turn_offsets: NDArray[np.int64]  # (m + 1,) CSR offsets into turn_targets
    turn_targets: NDArray[np.int32]  # (k,) segment entered by each turn
    driving_side: DrivingSide = "right"

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                object.__setattr__(self, f.name, _readonly(value))
        self._validate()

    # -- invariants -----------------------------------------------------------------------------------------
    def _validate(self) -> None:
        m = self.segment_start_node.shape[0]
        n = self.node_lonlat.shape[0]
        expect = {
            "node_lonlat": ((n, 2), np.float64),
            "node_ids": ((n,), np.int64),
            "segment_start_node": ((m,), np.int32),
            "segment_end_node": ((m,), np.int32),
            "geometry_offsets": ((m + 1,), np.int64),
            "length_m": ((m,), np.float64),
            "road_class": ((m,), np.int8),
            "maxspeed_kmh": ((m,), np.float64),
            "lanes": ((m,), np.int8),
            "way_id": ((m,), np.int64),
            "oneway": ((m,), np.bool_),
            "roundabout": ((m,), np.bool_),
            "end_control": ((m,), np.uint8),
            "turn_offsets": ((m + 1,), np.int64),
        }
        for name, (shape, dtype) in expect.items():
            array = getattr(self, name)
            if array.shape != shape or array.dtype != dtype:
                raise NetworkError(f"{name}: expected {dtype.__name__} {shape}, got {array.dtype} {array.shape}")
        if self.geometry_lonlat.ndim != 2 or self.geometry_lonlat.shape[1] != 2:
            raise NetworkError("geometry_lonlat must have shape (p, 2)")
        if self.turn_targets.dtype != np.int32 or self.turn_targets.ndim != 1:
            raise NetworkError("turn_targets must be a 1-d int32 array")
        off = self.geometry_offsets
        if m and (off[0] != 0 or off[-1] != self.geometry_lonlat.shape[0] or np.any(np.diff(off) < 2)):
            raise NetworkError("geometry_offsets must start at 0, end at p, and give each segment >= 2 points")
        toff = self.turn_offsets
        if toff[0] != 0 or toff[-1] != self.turn_targets.shape[0] or np.any(np.diff(toff) < 0):
            raise NetworkError("turn_offsets must be non-decreasing from 0 to the number of turns")
        if m and (
            self.segment_start_node.min() < 0 or max(self.segment_start_node.max(), self.segment_end_node.max()) >= n
        ):
            raise NetworkError("segment nodes must index node_lonlat")
        if self.turn_targets.size:
            if self.turn_targets.min() < 0 or self.turn_targets.max() >= m:
                raise NetworkError("turn_targets must index segments")
            # A turn from s must enter a segment that starts where s ends.
            if np.any(self.segment_start_node[self.turn_targets] != self.segment_end_node[self.turn_sources]):
                raise NetworkError("a turn connects segments that do not meet at a node")
        if self.road_class.size and (self.road_class.min() < 0 or self.road_class.max() >= len(ROAD_CLASSES)):
            raise NetworkError("road_class must index ROAD_CLASSES")
        if self.driving_side not in ("right", "left"):
            raise NetworkError("driving_side must be 'right' or 'left'")

    # -- sizes and views ------------------------------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        return int(self.node_lonlat.shape[0])

    @property
    def n_segments(self) -> int:
        return int(self.segment_start_node.shape[0])

    @property
    def n_turns(self) -> int:
        return int(self.turn_targets.shape[0])

    @cached_property
    def turn_sources(self) -> NDArray[np.int32]:
        """(k,) the segment each turn leaves."""
        counts = np.diff(self.turn_offsets)
        return _readonly(np.repeat(np.arange(self.n_segments, dtype=np.int32), counts))

    @cached_property
    def segment_end_radians(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(m,) longitude and (m,) latitude, in radians, of each segment's end node (for A* bounds)."""
        end = self.node_lonlat[self.segment_end_node]
        return _readonly(np.radians(end[:, 0])), _readonly(np.radians(end[:, 1]))

    def successors(self, segment: int) -> NDArray[np.int32]:
        """Segments reachable from ``segment`` by one turn."""
        return self.turn_targets[self.turn_offsets[segment] : self.turn_offsets[segment + 1]]

    def geometry(self, segment: int) -> NDArray[np.float64]:
        """(q, 2) polyline of one segment in driving direction."""
        return self.geometry_lonlat[self.geometry_offsets[segment] : self.geometry_offsets[segment + 1]]

    def path_points(self, segments: NDArray[np.int64]) -> NDArray[np.float64]:
        """(p, 2) the polylines of consecutive ``segments`` (k,) as one, each junction point once (a segment's
        first point is the one before's last): gathered in one indexing, not a slice per segment."""
        segments = np.asarray(segments, dtype=np.int64)
        if segments.shape[0] == 0:
            return np.zeros((0, 2))
        starts = self.geometry_offsets[segments].astype(np.int64)
        starts[1:] += 1
        stops = self.geometry_offsets[segments + 1].astype(np.int64)
        counts = np.maximum(stops - starts, 0)
        # Each range start..stop laid end to end: a running index, shifted at every range's first element.
        shift = np.repeat(starts - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
        return self.geometry_lonlat[np.arange(int(counts.sum())) + shift]

    def turn_matrix(self) -> sp.csr_matrix:
        """(m, m) sparse adjacency of the turn graph; entry (s, t) holds turn id + 1."""
        data = np.arange(1, self.n_turns + 1, dtype=np.int64)
        return sp.csr_matrix((data, self.turn_targets, self.turn_offsets), shape=(self.n_segments,) * 2)

    @property
    def bbox(self) -> tuple[float, float, float, float]:
        """(min_lon, min_lat, max_lon, max_lat) of all geometry."""
        if not self.geometry_lonlat.size:
            raise EmptyNetworkError("an empty network has no bounding box")
        lo = self.geometry_lonlat.min(axis=0)
        hi = self.geometry_lonlat.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    @cached_property
    def segment_bearings(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Headings (degrees from north) as a segment starts and as it ends, each over ``BEARING_REACH_M``."""
        return _end_bearings(self.geometry_offsets, self.geometry_lonlat)

    @cached_property
    def turn_angles(self) -> NDArray[np.float64]:
        """(k,) signed heading change of each turn in (-180, 180]; positive is a left turn."""
        start_bearing, end_bearing = self.segment_bearings
        return _readonly(signed_turn_deg(end_bearing[self.turn_sources], start_bearing[self.turn_targets]))

    @cached_property
    def turn_is_u(self) -> NDArray[np.bool_]:
        """(k,) which turns are U-turns (see ``u_turn_mask``)."""
        mask = u_turn_mask(
            self.turn_sources,
            self.turn_targets,
            self.segment_start_node,
            self.segment_end_node,
            self.way_id,
            self.turn_angles,
        )
        return _readonly(mask)

    @cached_property
    def _turn_keys(self) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        keys = self.turn_sources.astype(np.int64) * self.n_segments + self.turn_targets
        order = np.argsort(keys, kind="stable")
        return keys[order], order

    def turn_ids(self, sources: NDArray[np.integer], targets: NDArray[np.integer]) -> NDArray[np.int64]:
        """(n,) the id of the turn from each ``sources[i]`` into ``targets[i]``; an error names the first pair
        that is not a turn (a segment path that jumps)."""
        sources = np.asarray(sources, dtype=np.int64)
        targets = np.asarray(targets, dtype=np.int64)
        keys, order = self._turn_keys
        wanted = sources * self.n_segments + targets
        at = np.minimum(np.searchsorted(keys, wanted), max(keys.shape[0] - 1, 0))
        found = keys.shape[0] > 0 and keys[at] == wanted
        if not np.all(found):
            bad = int(np.argmin(found)) if np.ndim(found) else 0
            raise NetworkError(f"no turn from segment {int(sources[bad])} into segment {int(targets[bad])}")
        return order[at]

    def path_turns(self, segment_path: NDArray[np.integer]) -> NDArray[np.int64]:
        """(n - 1,) turn ids along a path of n segments."""
        path = np.asarray(segment_path, dtype=np.int64)
        if path.ndim != 1 or path.shape[0] == 0:
            raise NetworkError("a segment path needs at least one segment")
        if path.min() < 0 or path.max() >= self.n_segments:
            raise NetworkError(f"segment ids must lie in 0..{self.n_segments - 1}")
        return self.turn_ids(path[:-1], path[1:])

    @cached_property
    def version(self) -> str:
        """Content hash of every array and the driving side: the network's version."""
        digest = hashlib.blake2b(digest_size=16)
        for name, array in self.arrays().items():
            digest.update(f"{name}:{array.dtype.str}:{array.shape}".encode())
            digest.update(array.tobytes())
        digest.update(f"driving_side:{self.driving_side}".encode())
        return digest.hexdigest()

    def arrays(self) -> dict[str, NDArray]:
        """Every array field by name, in declaration order (what an artifact stores)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if isinstance(getattr(self, f.name), np.ndarray)}

    # -- derived networks -----------------------------------------------------------------------------------
    def subnetwork(self, keep_segments: NDArray[np.bool_]) -> RoadNetwork:
        """The network restricted to ``keep_segments`` (m,) — turns between kept segments survive, nodes are
        compacted, and order is preserved."""
        keep = np.asarray(keep_segments, dtype=bool)
        if keep.shape != (self.n_segments,):
            raise NetworkError("keep_segments must have one entry per segment")
        new_index = np.full(self.n_segments, -1, dtype=np.int64)
        new_index[keep] = np.arange(int(keep.sum()))
        turn_keep = keep[self.turn_sources] & keep[self.turn_targets]
        targets = new_index[self.turn_targets[turn_keep]].astype(np.int32)
        turn_counts = np.bincount(self.turn_sources[turn_keep], minlength=self.n_segments)[keep]
        turn_offsets = np.concatenate([[0], np.cumsum(turn_counts)]).astype(np.int64)

        point_counts = np.diff(self.geometry_offsets)
        point_keep = np.repeat(keep, point_counts)
        geometry_offsets = np.concatenate([[0], np.cumsum(point_counts[keep])]).astype(np.int64)

        used = np.zeros(self.n_nodes, dtype=bool)
        used[self.segment_start_node[keep]] = True
        used[self.segment_end_node[keep]] = True
        node_index = np.cumsum(used) - 1
        return RoadNetwork(
            node_lonlat=self.node_lonlat[used],
            node_ids=self.node_ids[used],
            segment_start_node=node_index[self.segment_start_node[keep]].astype(np.int32),
            segment_end_node=node_index[self.segment_end_node[keep]].astype(np.int32),
            geometry_offsets=geometry_offsets,
            geometry_lonlat=self.geometry_lonlat[point_keep],
            length_m=self.length_m[keep],
            road_class=self.road_class[keep],
            maxspeed_kmh=self.maxspeed_kmh[keep],
            lanes=self.lanes[keep],
            way_id=self.way_id[keep],
            oneway=self.oneway[keep],
            roundabout=self.roundabout[keep],
            end_control=self.end_control[keep],
            turn_offsets=turn_offsets,
            turn_targets=targets,
            driving_side=self.driving_side,
        )


def _end_bearings(
    geometry_offsets: NDArray[np.int64], geometry_lonlat: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Start and end headings of every segment, each measured over the first/last ``BEARING_REACH_M``."""
    lon = geometry_lonlat[:, 0]
    lat = geometry_lonlat[:, 1]
    steps = np.zeros(lon.shape[0])
    steps[1:] = haversine_m(lon[:-1], lat[:-1], lon[1:], lat[1:])
    first = geometry_offsets[:-1]
    last = geometry_offsets[1:] - 1
    steps[first] = 0.0  # distances do not run across segment boundaries
    cumulative = np.cumsum(steps)  # non-decreasing over the whole array, so searchsorted works per segment
    ahead = np.searchsorted(cumulative, cumulative[first] + BEARING_REACH_M, side="left")
    ahead = np.clip(ahead, first + 1, last)
    behind = np.searchsorted(cumulative, cumulative[last] - BEARING_REACH_M, side="right") - 1
    behind = np.clip(behind, first, last - 1)
    start = initial_bearing_deg(lon[first], lat[first], lon[ahead], lat[ahead])
    end = initial_bearing_deg(lon[behind], lat[behind], lon[last], lat[last])
    return _readonly(start), _readonly(end)


def u_turn_mask(
    sources: NDArray[np.integer],
    targets: NDArray[np.integer],
    segment_start_node: NDArray[np.integer],
    segment_end_node: NDArray[np.integer],
    way_id: NDArray[np.integer],
    angle_deg: NDArray[np.float64],
) -> NDArray[np.bool_]:
    """(k,) which turns are U-turns: back onto the same way where it came from, or a heading change beyond
    ``U_TURN_MIN_DEG`` (e.g. across a divided road)."""
    back_on_twin = (segment_end_node[targets] == segment_start_node[sources]) & (way_id[targets] == way_id[sources])
    return back_on_twin | (np.abs(angle_deg) > U_TURN_MIN_DEG)


def polyline_lengths_m(geometry_offsets: NDArray[np.int64], geometry_lonlat: NDArray[np.float64]) -> NDArray:
    """(m,) length in metres of each polyline in a flat (offsets, points) geometry store."""
    lon = geometry_lonlat[:, 0]
    lat = geometry_lonlat[:, 1]
    steps = haversine_m(lon[:-1], lat[:-1], lon[1:], lat[1:])
    cumulative = np.concatenate([[0.0], np.cumsum(steps)])
    return cumulative[geometry_offsets[1:] - 1] - cumulative[geometry_offsets[:-1]]


def _apply_restrictions(
    restrictions: list[TurnRestriction],
    counts: NDArray[np.int64],
    way: NDArray[np.int64],
    end: NDArray[np.int64],
    targets: NDArray[np.int64],
    keep: NDArray[np.bool_],
) -> tuple[int, int, int]:
    """Clears ``keep`` (k,) for the candidate turns the restrictions forbid (``counts`` (m,) candidate turns per
    segment, in order; ``targets`` (k,) their segments): a "no" bans turns from ``from_way`` at ``via_node`` into
    ``to_way``, an "only" every other. Returns (restrictions applied, restrictions matching no turn, turns
    removed)."""
    applied = unmatched = restricted = 0
    if not restrictions:
        return applied, unmatched, restricted
    first_turn = np.concatenate([[0], np.cumsum(counts)])
    ending: dict[tuple[int, int], list[int]] = {}
    for s, (w, e) in enumerate(zip(way.tolist(), end.tolist(), strict=True)):
        ending.setdefault((w, e), []).append(s)
    for r in restrictions:
        matched = False
        for s in ending.get((r.from_way, r.via_node), []):
            span = slice(first_turn[s], first_turn[s + 1])
            into_to_way = way[targets[span]] == r.to_way
            if not into_to_way.any():
                continue
            matched = True
            banned = into_to_way if r.kind == "no" else ~into_to_way
            restricted += int((keep[span] & banned).sum())
            keep[span] &= ~banned
        applied += matched
        unmatched += not matched
    return applied, unmatched, restricted


def build_road_network(
    *,
    node_lonlat: NDArray[np.float64],
    node_ids: NDArray[np.int64],
    segment_start_node: NDArray[np.integer],
    segment_end_node: NDArray[np.integer],
    geometry_offsets: NDArray[np.integer],
    geometry_lonlat: NDArray[np.float64],
    road_class: NDArray[np.integer],
    maxspeed_kmh: NDArray[np.floating],
    lanes: NDArray[np.integer],
    way_id: NDArray[np.integer],
    oneway: NDArray[np.bool_],
    roundabout: NDArray[np.bool_],
    end_control: NDArray[np.integer],
    restrictions: Iterable[TurnRestriction] = (),
    u_turns: UTurnPolicy = "all",
    driving_side: DrivingSide = "right",
) -> tuple[RoadNetwork, BuildReport]:
    """Build the turn graph over directed segments and return the network with a report.

    Every pair (s, t) with ``end_node[s] == start_node[t]`` is a turn, except U-turns removed by ``u_turns``
    (``"dead_ends"`` keeps a U-turn only where it is the segment's one way on) and turns removed by
    ``restrictions``. Lengths are computed from the geometry. Array shapes are as in ``RoadNetwork``.
    """
    if u_turns not in ("all", "dead_ends", "none"):
        raise NetworkError(f"u_turns must be 'all', 'dead_ends' or 'none', not {u_turns!r}")
    start = np.asarray(segment_start_node, dtype=np.int64)
    end = np.asarray(segment_end_node, dtype=np.int64)
    m = start.shape[0]
    n = int(np.asarray(node_lonlat).shape[0])
    if m > _INT32_MAX or n > _INT32_MAX:
        raise NetworkError("networks are limited to 2**31 - 1 segments and nodes")
    if m == 0:
        raise EmptyNetworkError("no drivable segments")
    offsets = np.asarray(geometry_offsets, dtype=np.int64)
    points = np.asarray(geometry_lonlat, dtype=np.float64)
    if offsets.shape != (m + 1,) or np.any(np.diff(offsets) < 2):
        raise NetworkError("each segment needs a geometry of at least two points")

    # All candidate turns: for segment s, every segment leaving the node where s ends.
    by_start = np.argsort(start, kind="stable")
    out_offsets = np.concatenate([[0], np.cumsum(np.bincount(start, minlength=n))])
    counts = out_offsets[end + 1] - out_offsets[end]
    sources = np.repeat(np.arange(m), counts)
    first_of_source = np.repeat(np.cumsum(counts) - counts, counts)
    targets = by_start[out_offsets[end[sources]] + (np.arange(sources.shape[0]) - first_of_source)]

    starts_b, ends_b = _end_bearings(offsets, points)
    angle = signed_turn_deg(ends_b[sources], starts_b[targets])
    way = np.asarray(way_id, dtype=np.int64)
    is_u = u_turn_mask(sources, targets, start, end, way, angle)
    keep = np.ones(sources.shape[0], dtype=bool)
    if u_turns == "none":
        keep &= ~is_u
    elif u_turns == "dead_ends":
        other_ways_on = np.bincount(sources[~is_u], minlength=m)
        keep &= ~is_u | (other_ways_on[sources] == 0)
    u_dropped = int((~keep).sum())

    applied, unmatched, restricted = _apply_restrictions(list(restrictions), counts, way, end, targets, keep)

    sources = sources[keep]
    targets = targets[keep]
    turn_offsets = np.concatenate([[0], np.cumsum(np.bincount(sources, minlength=m))]).astype(np.int64)
    network = RoadNetwork(
        node_lonlat=np.asarray(node_lonlat, dtype=np.float64),
        node_ids=np.asarray(node_ids, dtype=np.int64),
        segment_start_node=start.astype(np.int32),
        segment_end_node=end.astype(np.int32),
        geometry_offsets=offsets,
        geometry_lonlat=points,
        length_m=polyline_lengths_m(offsets, points),
        road_class=np.asarray(road_class, dtype=np.int8),
        maxspeed_kmh=np.asarray(maxspeed_kmh, dtype=np.float64),
        lanes=np.asarray(lanes, dtype=np.int8),
        way_id=way,
        oneway=np.asarray(oneway, dtype=bool),
        roundabout=np.asarray(roundabout, dtype=bool),
        end_control=np.asarray(end_control, dtype=np.uint8),
        turn_offsets=turn_offsets,
        turn_targets=targets.astype(np.int32),
        driving_side=driving_side,
    )
    report = BuildReport(
        turns=network.n_turns,
        u_turns_dropped=u_dropped,
        restrictions_applied=applied,
        restrictions_unmatched=unmatched,
        turns_restricted=restricted,
    )
    return network, report


#: which part of a network an import keeps: the largest strongly connected component (every segment reaches
#: every other: routes and Z exist between any two), the largest weakly connected one (also the roads that
#: only lead out of it or only into it, e.g. one-way roads cut at an extract's edge: some pairs then have no
#: route), or every road
COMPONENTS: tuple[str, ...] = Components.__args__  # type: ignore[attr-defined]


def keep_components(network: RoadNetwork, which: str = "strong") -> tuple[RoadNetwork, ComponentReport]:
    """The part of the network that ``which`` (``COMPONENTS``) keeps, and what it dropped."""
    if which not in COMPONENTS:
        raise ValueError(f"unknown component choice {which!r}: use one of {', '.join(COMPONENTS)}")
    if network.n_segments == 0:
        raise EmptyNetworkError("no segments to keep")
    if which == "all":
        n_components = int(connected_components(network.turn_matrix(), directed=True, connection="strong")[0])
        keep = np.ones(network.n_segments, dtype=bool)
    else:
        n_components, labels = connected_components(network.turn_matrix(), directed=True, connection=which)
        keep = labels == int(np.argmax(np.bincount(labels)))
    sub = network.subnetwork(keep) if not keep.all() else network
    report = ComponentReport(
        components=int(n_components),
        segments_kept=sub.n_segments,
        segments_dropped=network.n_segments - sub.n_segments,
        km_kept=float(network.length_m[keep].sum() / 1000.0),
        km_dropped=float(network.length_m[~keep].sum() / 1000.0),
        turns_dropped=network.n_turns - sub.n_turns,
        kept=which,
    )
    return sub, report


def largest_strong_component(network: RoadNetwork) -> tuple[RoadNetwork, ComponentReport]:
    """Keep the largest strongly connected component of the turn graph (every kept segment can reach every
    other), so that partition functions and routes exist between any two kept segments."""
    return keep_components(network, "strong")
