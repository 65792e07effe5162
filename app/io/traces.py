"""GPS trace readers: GPX (gpxpy), the Porto taxi challenge CSV, a plain CSV and GeoJSON.

Every reader returns ``ReadResult``: the traces it could read and, for the rest, errors that name the file,
the line (or feature) and the reason. One bad trip never stops the good ones from importing. Coordinates
must be finite, within [-180, 180] × [-90, 90]; times, where given, must not decrease within a trace.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import gpxpy
import gpxpy.gpx
import numpy as np

from models.errors import ProcabError
from models.matching.trace import Trace

PORTO_INTERVAL_S = 15.0
PORTO_TAGS = ("CALL_TYPE", "ORIGIN_STAND", "DAY_TYPE")
FORMATS = ("porto", "gpx", "csv", "geojson")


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
    stem = path.name.split(".")[0]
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
            key = ((row.get("user") or "").strip() or user, (row.get("trip") or "").strip() or path.stem)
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
        trip = str(properties.get("trip", f"{path.stem}:{i}"))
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


def _open_text(path: Path):
    if not path.is_file():
        raise TraceReadError(f"{path}: no such file")
    return path.open(newline="", encoding="utf-8")


def read_traces(path: str | Path, fmt: str, user: str | None = None) -> ReadResult:
    """Read a trace file in one of ``FORMATS``."""
    path = Path(path)
    if fmt == "porto":
        return read_porto(path)
    if fmt == "gpx":
        return read_gpx(path, user)
    if fmt == "csv":
        return read_csv(path, user)
    if fmt == "geojson":
        return read_geojson(path, user)
    raise TraceReadError(f"unknown trace format {fmt!r}: use one of {', '.join(FORMATS)}")


def summarise_errors(errors: Iterable[ReadError], limit: int = 10) -> list[str]:
    errors = list(errors)
    lines = [str(e) for e in errors[:limit]]
    if len(errors) > limit:
        lines.append(f"… and {len(errors) - limit} more")
    return lines
