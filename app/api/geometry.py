"""Geometry in the formats clients know: GeoJSON LineStrings ([lon, lat]), polyline6 strings and polyline
(precision 5, OSRM's and Google's default)."""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
import polyline
from numpy.typing import NDArray

from app.api.errors import invalid
from models.evaluation.drivers import path_polyline
from models.network.roads import RoadNetwork

GeometryFormat = Literal["geojson", "polyline6", "polyline"]


def significant(value: float, digits: int = 6) -> float:
    """A probability (or any float) to ``digits`` significant digits: tiny ones keep their size."""
    return float(f"{value:.{digits}g}")


def parse_lonlat(field: str, text: str) -> tuple[float, float]:
    """'LON,LAT' → (lon, lat), checked."""
    parts = text.split(",")
    if len(parts) != 2:
        raise invalid(field, f"expected LON,LAT, got {text!r}")
    try:
        lon, lat = float(parts[0]), float(parts[1])
    except ValueError:
        raise invalid(field, f"expected two numbers LON,LAT, got {text!r}") from None
    if not (np.isfinite(lon) and np.isfinite(lat)):
        raise invalid(field, "coordinates must be finite")
    if not (-180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0):
        raise invalid(field, f"[{lon}, {lat}] is outside lon −180…180, lat −90…90")
    return lon, lat


def path_geometry(network: RoadNetwork, segments: NDArray[np.int64], fmt: GeometryFormat) -> Any:
    """The whole segments of a path as a line in ``fmt``."""
    line = np.zeros((0, 2)) if segments.shape[0] == 0 else path_polyline(network, segments)
    return line_geometry(line, fmt)


def line_geometry(line: NDArray[np.float64], fmt: GeometryFormat) -> Any:
    """(p, 2) [lon, lat] points as a GeoJSON LineString, a polyline6 string (6 decimals: ~0.1 m) or a polyline
    one (5 decimals: ~1 m); a point that rounds to the one before it (a projection next to a vertex) is left
    out, both ends always kept."""
    # rint(x·10^k)/10^k is the double nearest the k-decimal value (one correctly rounded division), as round(x, k)
    # gives, but for the whole line at once.
    scale = 1e5 if fmt == "polyline" else 1e6
    rounded = np.rint(np.asarray(line, dtype=np.float64).reshape(-1, 2) * scale) / scale
    keep = np.ones(rounded.shape[0], dtype=np.bool_)
    keep[1:-1] = (rounded[1:-1] != rounded[:-2]).any(axis=1)
    coordinates = rounded[keep].tolist()
    if len(coordinates) >= 3 and coordinates[-1] == coordinates[-2]:
        del coordinates[-2]
    if fmt in ("polyline6", "polyline"):
        return polyline.encode([(lat, lon) for lon, lat in coordinates], 6 if fmt == "polyline6" else 5)
    return {"type": "LineString", "coordinates": coordinates}


def segment_feature(network: RoadNetwork, segment: int, properties: dict[str, Any]) -> dict[str, Any]:
    line = network.geometry(segment)
    return {
        "type": "Feature",
        "geometry": {"type": "LineString", "coordinates": [[round(float(x), 6), round(float(y), 6)] for x, y in line]},
        "properties": {"segment_id": segment, **properties},
    }
