"""GPS trace readers: GPX (gpxpy), the Porto taxi challenge CSV, a plain CSV, GeoJSON and taxi fixes with an
occupancy flag (the Cabspotting layout), each plain or compressed (gzip, bzip2: recognised by their first bytes).

Every reader returns ``ReadResult``: the traces it could read and, for the rest, errors that name the file,
the line (or feature) and the reason. One bad trip never stops the good ones from importing. Coordinates
must be finite, within [-180, 180] × [-90, 90]; times, where given, must not decrease within a trace.
"""

from __future__ import annotations

import bz2
import csv
import gzip
import io
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from itertools import pairwise
from pathlib import Path
from typing import IO

import gpxpy
import gpxpy.gpx
import numpy as np

from models.errors import ProcabError
from models.matching.trace import Trace

PORTO_INTERVAL_S = 15.0
PORTO_TAGS = ("CALL_TYPE", "ORIGIN_STAND", "DAY_TYPE")
FORMATS = ("porto", "gpx", "csv", "geojson", "cabspotting")
#: a trace's ``kind`` tag: a whole trip (its ends are an origin and a destination) or a piece of one seen between
#: entering and leaving the map (a route-choice demonstration whose ends are not where the trip began or ended)
KIND_TAG = "kind"
TRIP, PIECE = "trip", "piece"


class TraceReadError(ProcabError):
    """A trace file cannot be read at all."""


@dataclass(frozen=True)
class ReadError:
    file: str
    line: int | None  # line number (CSV), feature index (GeoJSON) or track number (GPX); None for the file
    reason: str

    def __str__(self) -> str:
        where = f"{self.file}:{self.line}" if self.line is not None else self.file
        return f"{where}: {self.reason}"


@dataclass
class ReadResult:
    traces: list[Trace] = field(default_factory=list)
    errors: list[ReadError] = field(default_factory=list)


def validate_points(points: np.ndarray) -> str | None:
    """Why (n, 3) [lon, lat, t] points are unusable, or None."""
    if points.shape[0] == 0:
        return "no points"
    lon, lat, t = points[:, 0], points[:, 1], points[:, 2]
    if not (np.all(np.isfinite(lon)) and np.all(np.isfinite(lat))):
        return "a coordinate is not a finite number"
    if np.any(np.abs(lon) > 180.0) or np.any(np.abs(lat) > 90.0):
        return "a coordinate is outside [-180, 180] × [-90, 90]"
    timed = np.isfinite(t)
    if timed.any() and not timed.all():
        return "some points have times and others do not"
    if timed.all() and np.any(np.diff(t) < 0):
        return "times decrease"
    return None


def _add(
    result: ReadResult,
    file: str,
    line: int | None,
    trip: str,
    points: np.ndarray,
    user: str | None,
    tags: dict[str, str] | None = None,
) -> None:
    problem = validate_points(points)
    if problem is not None:
        result.errors.append(ReadError(file, line, f"trip {trip}: {problem}"))
    else:
        result.traces.append(Trace(trip=trip, points=points, user=user, tags=tags or {}))


def read_porto(path: Path) -> ReadResult:
    """The ECML/PKDD 2015 taxi CSV: POLYLINE is a JSON list of [lon, lat] every 15 s from TIMESTAMP;
    TAXI_ID is the user, TRIP_ID the trip; CALL_TYPE, ORIGIN_STAND, DAY_TYPE are kept as tags."""
    result = ReadResult()
    with _open_text(path) as handle:
        reader = csv.DictReader(handle)
        missing = {"TRIP_ID", "TAXI_ID", "TIMESTAMP", "POLYLINE"} - set(reader.fieldnames or ())
        if missing:
            raise TraceReadError(f"{path}: not a Porto taxi CSV (missing columns {', '.join(sorted(missing))})")
        for row in reader:
            line = reader.line_num
            trip = (row.get("TRIP_ID") or "").strip()
            try:
                start = float(row["TIMESTAMP"])
                coordinates = json.loads(row["POLYLINE"])
                points = np.array([[float(lon), float(lat)] for lon, lat in coordinates], dtype=np.float64)
            except (ValueError, TypeError, json.JSONDecodeError) as exc:
                result.errors.append(ReadError(str(path), line, f"trip {trip or '?'}: unreadable row ({exc})"))
                continue
            if not trip:
                result.errors.append(ReadError(str(path), line, "no TRIP_ID"))
                continue
            times = start + PORTO_INTERVAL_S * np.arange(points.shape[0])
            points3 = np.column_stack([points.reshape(-1, 2), times]) if points.size else np.zeros((0, 3))
            tags = {key: (row.get(key) or "").strip() for key in PORTO_TAGS if row.get(key)}
            _add(result, str(path), line, trip, points3, (row.get("TAXI_ID") or "").strip() or None, tags)
    return result


def _epoch(moment: datetime | None) -> float:
    if moment is None:
        return math.nan
    if moment.tzinfo is None:
        moment = moment.replace(tzinfo=UTC)
    return moment.timestamp()


def read_gpx(path: Path, user: str | None = None) -> ReadResult:
    """GPX 1.0/1.1: each track segment is a trace (routes too, without times)."""
    result = ReadResult()
    try:
        with _open_text(path) as handle:
            document = gpxpy.parse(handle)
    except (gpxpy.gpx.GPXException, ValueError) as exc:
        raise TraceReadError(f"{path}: not a readable GPX file ({exc})") from None
    stem = _stem(path)
    for t, track in enumerate(document.tracks):
        for s, segment in enumerate(track.segments):
            points = np.array(
                [[p.longitude, p.latitude, _epoch(p.time)] for p in segment.points], dtype=np.float64
            ).reshape(-1, 3)
            _add(result, str(path), t + 1, f"{stem}:{t}:{s}", points, user)
    for r, route in enumerate(document.routes):
        points = np.array([[p.longitude, p.latitude, math.nan] for p in route.points], dtype=np.float64).reshape(-1, 3)
        _add(result, str(path), r + 1, f"{stem}:route{r}", points, user)
    return result


def read_csv(path: Path, user: str | None = None) -> ReadResult:
    """A plain CSV with a header ``lon,lat,time[,user,trip]`` (time in epoch seconds or ISO 8601); rows of
    one (user, trip) form a trace, in file order."""
    result = ReadResult()
    groups: dict[tuple[str | None, str], list[tuple[int, list[float]]]] = {}
    with _open_text(path) as handle:
        reader = csv.DictReader(handle)
        fields = set(reader.fieldnames or ())
        if not {"lon", "lat", "time"} <= fields:
            raise TraceReadError(f"{path}: a trace CSV needs the columns lon, lat, time (found {sorted(fields)})")
        bad_trips: set[tuple[str | None, str]] = set()
        for row in reader:
            line = reader.line_num
            key = ((row.get("user") or "").strip() or user, (row.get("trip") or "").strip() or _stem(path))
            try:
                values = [float(row["lon"]), float(row["lat"]), _parse_time(row["time"])]
            except (ValueError, TypeError) as exc:
                result.errors.append(ReadError(str(path), line, f"trip {key[1]}: {exc}"))
                bad_trips.add(key)
                continue
            groups.setdefault(key, []).append((line, values))
    for key, rows in groups.items():
        if key in bad_trips:
            continue
        _add(result, str(path), rows[0][0], key[1], np.array([v for _, v in rows], dtype=np.float64), key[0])
    return result


def _parse_time(text: str) -> float:
    text = text.strip()
    if not text:
        return math.nan
    try:
        return float(text)
    except ValueError:
        return _epoch(datetime.fromisoformat(text.replace("Z", "+00:00")))


#: Cabspotting-style fixes: a passenger trip is a run of occupied fixes with at most this many seconds between two
CAB_MAX_GAP_S = 300.0
#: … of at least this many fixes (shorter runs are a flag's flicker or a trip too short to show a route)
CAB_MIN_FIXES = 5
CAB_COLUMNS = ("taxi", "time", "lon", "lat", "occupied")


def read_cabspotting(path: Path, *, max_gap_s: float = CAB_MAX_GAP_S, min_fixes: int = CAB_MIN_FIXES) -> ReadResult:
    """Taxi fixes with an occupancy flag, a header ``taxi,time,lon,lat,occupied`` (time epoch s or ISO 8601,
    occupied 1/0; any row order): each taxi's occupied runs — consecutive occupied fixes at most ``max_gap_s``
    apart, at least ``min_fixes`` of them — are its trips, the taxi the user. A run that begins right after a
    vacant fix and ends right before one (each within ``max_gap_s``) is a whole trip, tagged ``kind=trip``;
    one cut by a gap instead (the taxi left the file's area, or its fixes stop) is tagged ``kind=piece``: a
    route-choice demonstration whose ends are not an origin and a destination. Trip ids are ``taxi-start``."""
    result = ReadResult()
    rows: dict[str, list[tuple[float, float, float, int, int]]] = {}
    with _open_text(path) as handle:
        reader = csv.DictReader(handle)
        missing = set(CAB_COLUMNS) - set(reader.fieldnames or ())
        if missing:
            raise TraceReadError(
                f"{path}: taxi fixes need the columns {', '.join(CAB_COLUMNS)} (missing {', '.join(sorted(missing))})"
            )
        for row in reader:
            line = reader.line_num
            taxi = (row["taxi"] or "").strip()
            try:
                flag = int(float(row["occupied"]))
                if flag not in (0, 1):
                    raise ValueError(f"occupied must be 0 or 1, not {row['occupied']!r}")
                fix = (_parse_time(row["time"]), float(row["lon"]), float(row["lat"]), flag, line)
            except (ValueError, TypeError) as exc:
                result.errors.append(ReadError(str(path), line, f"taxi {taxi or '?'}: {exc}"))
                continue
            if not taxi:
                result.errors.append(ReadError(str(path), line, "no taxi"))
                continue
            if not math.isfinite(fix[0]):
                result.errors.append(ReadError(str(path), line, f"taxi {taxi}: no time"))
                continue
            rows.setdefault(taxi, []).append(fix)
    for taxi, fixes in rows.items():
        fixes.sort(key=lambda f: f[0])  # stable: fixes of one second keep their file order
        table = np.array([f[:4] for f in fixes], dtype=np.float64)
        times, occupied = table[:, 0], table[:, 3] == 1.0
        gap = np.diff(times) > max_gap_s
        # a run breaks where the flag changes or the fixes stop for longer than max_gap_s
        starts_new = np.concatenate([[True], gap | (occupied[1:] != occupied[:-1])])
        bounds = np.append(np.nonzero(starts_new)[0], times.shape[0])
        for first, end in pairwise(bounds):
            last = end - 1
            if not occupied[first] or end - first < min_fixes:
                continue
            picked_up = first > 0 and not occupied[first - 1] and times[first] - times[first - 1] <= max_gap_s
            dropped_off = end < times.shape[0] and not occupied[end] and times[end] - times[last] <= max_gap_s
            kind = TRIP if picked_up and dropped_off else PIECE
            points = table[first:end, [1, 2, 0]]
            trip = f"{taxi}-{int(times[first])}"
            _add(result, str(path), fixes[first][4], trip, np.ascontiguousarray(points), taxi, {KIND_TAG: kind})
    return result


def read_geojson(path: Path, user: str | None = None) -> ReadResult:
    """GeoJSON LineString / MultiPoint geometries, Features or a FeatureCollection. Times come from a third
    coordinate, or from the properties ``times`` / ``coordTimes`` (epoch seconds or ISO 8601); ``user`` and
    ``trip`` properties name the trace."""
    result = ReadResult()
    try:
        with _open_text(path) as handle:
            document = json.load(handle)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise TraceReadError(f"{path}: not JSON ({exc})") from None
    features = _features(document)
    if features is None:
        raise TraceReadError(f"{path}: not a GeoJSON LineString, MultiPoint, Feature or FeatureCollection")
    for i, feature in enumerate(features):
        geometry = feature.get("geometry") or {}
        properties = feature.get("properties") or {}
        trip = str(properties.get("trip", f"{_stem(path)}:{i}"))
        if geometry.get("type") not in ("LineString", "MultiPoint"):
            result.errors.append(
                ReadError(str(path), i, f"trip {trip}: geometry {geometry.get('type')!r} is not a trace")
            )
            continue
        try:
            coordinates = geometry["coordinates"]
            times = properties.get("times", properties.get("coordTimes"))
            rows = []
            for j, position in enumerate(coordinates):
                if times is not None:
                    t = _parse_time(str(times[j]))
                elif len(position) >= 3:
                    t = float(position[2])
                else:
                    t = math.nan
                rows.append([float(position[0]), float(position[1]), t])
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            result.errors.append(ReadError(str(path), i, f"trip {trip}: unreadable coordinates or times ({exc})"))
            continue
        _add(
            result,
            str(path),
            i,
            trip,
            np.array(rows, dtype=np.float64).reshape(-1, 3),
            str(properties["user"]) if "user" in properties else user,
        )
    return result


def _features(document: object) -> list[dict] | None:
    if not isinstance(document, dict):
        return None
    kind = document.get("type")
    if kind == "FeatureCollection":
        return [f for f in document.get("features", []) if isinstance(f, dict)]
    if kind == "Feature":
        return [document]
    if kind in ("LineString", "MultiPoint"):
        return [{"type": "Feature", "geometry": document, "properties": {}}]
    return None


def _open_text(path: Path) -> IO[str]:
    """The file as UTF-8 text, decompressed when its first bytes say gzip or bzip2 (whatever its name)."""
    if not path.is_file():
        raise TraceReadError(f"{path}: no such file")
    with path.open("rb") as raw:
        magic = raw.read(3)
    if magic[:2] == b"\x1f\x8b":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8", newline="")
    if magic == b"BZh":
        return io.TextIOWrapper(bz2.open(path, "rb"), encoding="utf-8", newline="")
    return path.open(newline="", encoding="utf-8")


def _stem(path: Path) -> str:
    """The file's name without its format's extension and any compression's (``trips.csv.gz`` → ``trips``)."""
    name = path.name
    for suffix in (".gz", ".bz2"):
        name = name.removesuffix(suffix)
    return Path(name).stem


def read_traces(path: str | Path, fmt: str, user: str | None = None) -> ReadResult:
    """Read a trace file in one of ``FORMATS`` (plain, gzip or bzip2)."""
    path = Path(path)
    readers = {
        "porto": lambda: read_porto(path),
        "gpx": lambda: read_gpx(path, user),
        "csv": lambda: read_csv(path, user),
        "geojson": lambda: read_geojson(path, user),
        "cabspotting": lambda: read_cabspotting(path),
    }
    if fmt not in readers:
        raise TraceReadError(f"unknown trace format {fmt!r}: use one of {', '.join(FORMATS)}")
    try:
        return readers[fmt]()
    except UnicodeDecodeError as exc:
        raise TraceReadError(
            f"{path}: not UTF-8 text, nor gzip or bzip2 of it ({exc.reason} at byte {exc.start})"
        ) from None
    except (OSError, EOFError) as exc:  # a truncated or corrupt compressed file
        raise TraceReadError(f"{path}: cannot be read ({exc})") from None


def summarise_errors(errors: Iterable[ReadError], limit: int = 10) -> list[str]:
    errors = list(errors)
    lines = [str(e) for e in errors[:limit]]
    if len(errors) > limit:
        lines.append(f"… and {len(errors) - limit} more")
    return lines
