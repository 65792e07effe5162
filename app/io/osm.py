"""OpenStreetMap → RoadNetwork, read with pyosmium (``.osm.pbf``, ``.osm``, ``.osm.gz``, ``.osm.bz2``).

What counts as road: ways whose ``highway`` is in ``models.network.roads.ROAD_CLASSES``, minus areas, ways closed to
cars (``access``/``vehicle``/``motor_vehicle``/``motorcar`` = no, private, …; the most specific tag wins) and
``oneway=reversible`` ways (their direction changes with the hour, so no fixed turn graph can hold them;
routers such as OSRM skip them too). ``oneway=yes|true|1`` is forward only, ``-1|reverse`` backward only;
roundabouts (``junction=roundabout|circular``) and motorways are one-way unless tagged ``oneway=no``.

Ways are split at every node shared with another way (or met twice by the same way), so that segments run
between junctions. Nodes missing from a clipped extract cut their way there. Turn restriction relations
(``type=restriction``, ``no_*`` / ``only_*``, via a node) are applied; via-way restrictions are counted and
not applied. Traffic signals, stop and give-way nodes control the junction at the end of the segments that
approach them within ``CONTROL_REACH_M`` (respecting ``direction`` / ``traffic_signals:direction``).
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import osmium
from osmium.osm import NODE, RELATION, WAY

from models.errors import NetworkError
from models.network.features import parse_maxspeed
from models.network.geo import haversine_m
from models.network.roads import (
    CONTROL_GIVE_WAY,
    CONTROL_SIGNALS,
    CONTROL_STOP,
    ROAD_CLASS_INDEX,
    BuildReport,
    ComponentReport,
    DrivingSide,
    RoadNetwork,
    TurnRestriction,
    UTurnPolicy,
    build_road_network,
    keep_components,
)

OSM_SUFFIXES = (".osm.pbf", ".pbf", ".osm", ".osm.gz", ".osm.bz2", ".xml", ".xml.gz", ".xml.bz2")
CONTROL_REACH_M = 50.0
_CLOSED_ACCESS = {"no", "private", "agricultural", "forestry", "emergency", "military", "delivery"}
_ACCESS_KEYS = ("motorcar", "motor_vehicle", "vehicle", "access")  # most specific first
_FORWARD = {"yes", "true", "1"}
_BACKWARD = {"-1", "reverse"}
_CONTROLS = {"traffic_signals": CONTROL_SIGNALS, "stop": CONTROL_STOP, "give_way": CONTROL_GIVE_WAY}


class OsmImportError(NetworkError):
    """The file cannot be read as OpenStreetMap data, or holds no usable road network."""


@dataclass
class OsmImportReport:
    """What the import read, kept and dropped."""

    source: str
    ways_read: int = 0
    ways_used: int = 0
    ways_excluded: Counter[str] = field(default_factory=Counter)
    missing_node_refs: int = 0
    restrictions_read: int = 0
    restrictions_unsupported: Counter[str] = field(default_factory=Counter)
    build: BuildReport | None = None
    component: ComponentReport | None = None

    def as_dict(self) -> dict[str, object]:
        return {
            "source": self.source,
            "ways_read": self.ways_read,
            "ways_used": self.ways_used,
            "ways_excluded": dict(self.ways_excluded),
            "missing_node_refs": self.missing_node_refs,
            "restrictions_read": self.restrictions_read,
            "restrictions_unsupported": dict(self.restrictions_unsupported),
            "build": vars(self.build) if self.build else None,
            "component": vars(self.component) if self.component else None,
        }


@dataclass
class _Way:
    osm_id: int
    refs: list[int]
    lonlat: list[tuple[float, float]]
    road_class: int
    forward: bool
    backward: bool
    oneway: bool
    roundabout: bool
    maxspeed: tuple[float, float]  # km/h forward, backward (NaN unknown)
    lanes: tuple[int, int]  # forward, backward (0 unknown)


@dataclass
class _Control:
    bits: int
    direction: str  # "both", "forward" or "backward" relative to the way's node order


def _exclusion(tags: osmium.osm.TagList) -> str | None:
    """Why a highway way is not a car road, or None."""
    highway = tags.get("highway")
    if highway not in ROAD_CLASS_INDEX:
        return "not_drivable"
    if tags.get("area") == "yes":
        return "area"
    for key in _ACCESS_KEYS:
        value = tags.get(key)
        if value is not None:
            if value in _CLOSED_ACCESS:
                return "access"
            break
    if tags.get("oneway") == "reversible":
        return "reversible"
    return None


def _directions(tags: osmium.osm.TagList) -> tuple[bool, bool]:
    oneway = tags.get("oneway")
    if oneway in _FORWARD:
        return True, False
    if oneway in _BACKWARD:
        return False, True
    if oneway in ("no", "false", "0", "alternating"):
        return True, True
    implied = tags.get("junction") in ("roundabout", "circular") or tags.get("highway") == "motorway"
    return (True, not implied)


def _int_tag(value: str | None) -> int:
    if value is None:
        return 0
    try:
        number = int(float(value.split(";", 1)[0].strip()))
    except ValueError:
        return 0
    return number if 0 < number < 20 else 0


def _lanes(tags: osmium.osm.TagList, forward: bool, backward: bool) -> tuple[int, int]:
    total = _int_tag(tags.get("lanes"))
    lanes_fwd = _int_tag(tags.get("lanes:forward"))
    lanes_bwd = _int_tag(tags.get("lanes:backward"))
    if forward and backward:
        half = max(total // 2, 1) if total else 0
        return lanes_fwd or half, lanes_bwd or half
    return (total or lanes_fwd, 0) if forward else (0, total or lanes_bwd)


def _maxspeed(tags: osmium.osm.TagList) -> tuple[float, float]:
    both = parse_maxspeed(tags.get("maxspeed"))
    forward = parse_maxspeed(tags.get("maxspeed:forward"))
    backward = parse_maxspeed(tags.get("maxspeed:backward"))
    return (both if math.isnan(forward) else forward, both if math.isnan(backward) else backward)


def _control_of(tags: osmium.osm.TagList) -> _Control | None:
    bits = _CONTROLS.get(tags.get("highway") or "")
    if bits is None:
        return None
    direction = tags.get("traffic_signals:direction") or tags.get("direction") or "both"
    if direction not in ("forward", "backward"):
        direction = "both"
    return _Control(bits, direction)


def _restriction_kind(tags: osmium.osm.TagList) -> str | None:
    if "motorcar" in (tags.get("except") or ""):
        return None
    value = tags.get("restriction:motorcar") or tags.get("restriction:motor_vehicle") or tags.get("restriction")
    if value is None:
        return None
    if value.startswith("no_"):
        return "no"
    if value.startswith("only_"):
        return "only"
    return None


def read_osm(
    path: str | Path,
    *,
    u_turns: UTurnPolicy = "all",
    driving_side: DrivingSide = "right",
    keep_largest_component: bool = True,
    components: str = "strong",
    progress: Callable[[str], None] | None = None,
) -> tuple[RoadNetwork, OsmImportReport]:
    """Read an OSM file into a RoadNetwork: by default its largest strongly connected component;
    ``components`` "weak" keeps the largest weakly connected one, "all" every road (``models.network.roads.
    keep_components``); ``keep_largest_component=False`` keeps everything and reports nothing."""
    path = Path(path)
    say = progress or (lambda message: None)
    if not path.is_file():
        raise OsmImportError(f"{path}: no such file")
    if not path.name.lower().endswith(OSM_SUFFIXES):
        raise OsmImportError(f"{path}: not an OSM file (expected one of {', '.join(OSM_SUFFIXES)})")
    report = OsmImportReport(source=str(path))
    ways, controls, raw_restrictions = _read(path, report, say)
    if not ways:
        raise OsmImportError(f"{path}: no drivable ways")
    say(f"read {report.ways_used} drivable ways; splitting at junctions")
    network, build_report = _build(ways, controls, raw_restrictions, report, u_turns, driving_side)
    report.build = build_report
    if keep_largest_component:
        say({"strong": "keeping the largest strongly connected component",
             "weak": "keeping the largest weakly connected component",
             "all": "keeping every road"}.get(components, "keeping components"))  # fmt: skip
        network, report.component = keep_components(network, components)
    return network, report


def road_file_processor(path: Path) -> osmium.FileProcessor:
    """A pyosmium pass that yields highway nodes and ways (with node locations) and restriction relations;
    libosmium skips everything else before Python sees it."""
    highways = osmium.filter.KeyFilter("highway")
    highways.enable_for(NODE | WAY)
    restrictions = osmium.filter.TagFilter(("type", "restriction"))
    restrictions.enable_for(RELATION)
    return osmium.FileProcessor(str(path)).with_locations().with_filter(highways).with_filter(restrictions)


def _read(
    path: Path, report: OsmImportReport, say: Callable[[str], None]
) -> tuple[list[_Way], dict[int, _Control], list[tuple[int, int, int, str]]]:
    ways: list[_Way] = []
    controls: dict[int, _Control] = {}
    restrictions: list[tuple[int, int, int, str]] = []
    try:
        say(f"reading {path.name}")
        for obj in road_file_processor(path):
            if isinstance(obj, osmium.osm.Node):
                control = _control_of(obj.tags)
                if control is not None:
                    controls[obj.id] = control
            elif isinstance(obj, osmium.osm.Way):
                report.ways_read += 1
                why = _exclusion(obj.tags)
                if why is not None:
                    report.ways_excluded[why] += 1
                    continue
                _add_way(obj, ways, report)
            elif isinstance(obj, osmium.osm.Relation):
                _add_restriction(obj, restrictions, report)
    except RuntimeError as exc:  # libosmium reports unreadable input this way
        raise OsmImportError(f"{path}: cannot read OSM data ({exc})") from None
    return ways, controls, restrictions


def _add_way(obj: osmium.osm.Way, ways: list[_Way], report: OsmImportReport) -> None:
    tags = obj.tags
    forward, backward = _directions(tags)
    base = {
        "osm_id": obj.id,
        "road_class": ROAD_CLASS_INDEX[tags["highway"]],
        "forward": forward,
        "backward": backward,
        "oneway": not (forward and backward),
        "roundabout": tags.get("junction") in ("roundabout", "circular"),
        "maxspeed": _maxspeed(tags),
        "lanes": _lanes(tags, forward, backward),
    }
    # A clipped extract leaves refs without a location: each run of located nodes becomes its own piece.
    refs: list[int] = []
    lonlat: list[tuple[float, float]] = []
    used = False
    for node in obj.nodes:
        location = node.location
        if location.valid():
            refs.append(node.ref)
            lonlat.append((location.lon, location.lat))
            continue
        report.missing_node_refs += 1
        if len(refs) >= 2:
            ways.append(_Way(refs=refs, lonlat=lonlat, **base))  # type: ignore[arg-type]
            used = True
        refs, lonlat = [], []
    if len(refs) >= 2:
        ways.append(_Way(refs=refs, lonlat=lonlat, **base))  # type: ignore[arg-type]
        used = True
    if used:
        report.ways_used += 1
    else:
        report.ways_excluded["no_geometry"] += 1


def _add_restriction(
    obj: osmium.osm.Relation, restrictions: list[tuple[int, int, int, str]], report: OsmImportReport
) -> None:
    kind = _restriction_kind(obj.tags)
    if kind is None:
        return
    report.restrictions_read += 1
    members: dict[str, list[tuple[str, int]]] = {}
    for member in obj.members:
        members.setdefault(member.role, []).append((member.type, member.ref))
    from_, via, to = members.get("from", []), members.get("via", []), members.get("to", [])
    if len(via) != 1 or via[0][0] != "n":
        report.restrictions_unsupported["via_way" if via and via[0][0] == "w" else "malformed"] += 1
        return
    if len(from_) != 1 or len(to) != 1 or from_[0][0] != "w" or to[0][0] != "w":
        report.restrictions_unsupported["malformed"] += 1
        return
    restrictions.append((from_[0][1], via[0][1], to[0][1], kind))


def _build(
    ways: list[_Way],
    controls: dict[int, _Control],
    raw_restrictions: list[tuple[int, int, int, str]],
    report: OsmImportReport,
    u_turns: UTurnPolicy,
    driving_side: DrivingSide,
) -> tuple[RoadNetwork, BuildReport]:
    uses: Counter[int] = Counter()
    for way in ways:
        uses.update(way.refs)
        uses[way.refs[0]] += 1  # way ends are always segment ends
        uses[way.refs[-1]] += 1

    node_index: dict[int, int] = {}
    node_lonlat: list[tuple[float, float]] = []
    columns: dict[str, list] = {
        key: [] for key in ("start", "end", "road_class", "maxspeed", "lanes", "way", "oneway", "roundabout", "control")
    }
    geometry: list[tuple[float, float]] = []
    offsets = [0]

    def junction(ref: int, lonlat: tuple[float, float]) -> int:
        index = node_index.get(ref)
        if index is None:
            index = node_index[ref] = len(node_lonlat)
            node_lonlat.append(lonlat)
        return index

    def add_segment(way: _Way, chain: slice, reverse: bool) -> None:
        refs = way.refs[chain]
        points = way.lonlat[chain]
        if reverse:
            refs, points = refs[::-1], points[::-1]
        columns["start"].append(junction(refs[0], points[0]))
        columns["end"].append(junction(refs[-1], points[-1]))
        columns["road_class"].append(way.road_class)
        columns["maxspeed"].append(way.maxspeed[1] if reverse else way.maxspeed[0])
        columns["lanes"].append(way.lanes[1] if reverse else way.lanes[0])
        columns["way"].append(way.osm_id)
        columns["oneway"].append(way.oneway)
        columns["roundabout"].append(way.roundabout)
        columns["control"].append(_end_control(refs, points, controls, "backward" if reverse else "forward"))
        geometry.extend(points)
        offsets.append(len(geometry))

    for way in ways:
        cut = [i for i, ref in enumerate(way.refs) if uses[ref] >= 2]
        for a, b in itertools.pairwise(cut):
            chain = slice(a, b + 1)
            if way.forward:
                add_segment(way, chain, reverse=False)
            if way.backward:
                add_segment(way, chain, reverse=True)

    restrictions = [
        TurnRestriction(from_way=f, via_node=node_index[v], to_way=t, kind=k)  # type: ignore[arg-type]
        for f, v, t, k in raw_restrictions
        if v in node_index
    ]
    report.restrictions_unsupported["via_not_on_network"] += len(raw_restrictions) - len(restrictions)
    if not report.restrictions_unsupported["via_not_on_network"]:
        del report.restrictions_unsupported["via_not_on_network"]

    return build_road_network(
        node_lonlat=np.array(node_lonlat, dtype=np.float64).reshape(-1, 2),
        node_ids=np.array(list(node_index), dtype=np.int64),
        segment_start_node=np.array(columns["start"], dtype=np.int64),
        segment_end_node=np.array(columns["end"], dtype=np.int64),
        geometry_offsets=np.array(offsets, dtype=np.int64),
        geometry_lonlat=np.array(geometry, dtype=np.float64).reshape(-1, 2),
        road_class=np.array(columns["road_class"], dtype=np.int8),
        maxspeed_kmh=np.array(columns["maxspeed"], dtype=np.float64),
        lanes=np.array(columns["lanes"], dtype=np.int8),
        way_id=np.array(columns["way"], dtype=np.int64),
        oneway=np.array(columns["oneway"], dtype=bool),
        roundabout=np.array(columns["roundabout"], dtype=bool),
        end_control=np.array(columns["control"], dtype=np.uint8),
        restrictions=restrictions,
        u_turns=u_turns,
        driving_side=driving_side,
    )


def _end_control(refs: list[int], points: list[tuple[float, float]], controls: dict[int, _Control], travel: str) -> int:
    """CONTROL_* bits for traffic reaching the end of this chain (``travel`` is its direction on the way)."""
    bits = 0
    end_control = controls.get(refs[-1])
    if end_control is not None:
        bits |= end_control.bits  # at the junction itself it controls every approach
    distance = 0.0
    for i in range(len(refs) - 2, 0, -1):
        (lon1, lat1), (lon2, lat2) = points[i], points[i + 1]
        distance += float(haversine_m(lon1, lat1, lon2, lat2))
        if distance > CONTROL_REACH_M:
            break
        control = controls.get(refs[i])
        if control is not None and control.direction in ("both", travel):
            bits |= control.bits
    return bits
