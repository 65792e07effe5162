"""Vectorised spherical geometry on [lon, lat] degrees (WGS 84 treated as a sphere).

Distances are great-circle metres on a sphere of radius ``EARTH_RADIUS_M``; bearings are
degrees clockwise from north in [0, 360).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

EARTH_RADIUS_M = 6_371_008.8  # mean Earth radius (IUGG)


def haversine_m(lon1: ArrayLike, lat1: ArrayLike, lon2: ArrayLike, lat2: ArrayLike) -> NDArray[np.float64]:
    """Great-circle distance in metres between broadcastable arrays of points."""
    lon1r, lat1r, lon2r, lat2r = (np.radians(np.asarray(a, dtype=np.float64)) for a in (lon1, lat1, lon2, lat2))
    dlat = lat2r - lat1r
    dlon = lon2r - lon1r
    h = np.sin(dlat / 2.0) ** 2 + np.cos(lat1r) * np.cos(lat2r) * np.sin(dlon / 2.0) ** 2
    return 2.0 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(h, 0.0, 1.0)))


def initial_bearing_deg(lon1: ArrayLike, lat1: ArrayLike, lon2: ArrayLike, lat2: ArrayLike) -> NDArray[np.float64]:
    """Initial bearing from point 1 towards point 2, degrees clockwise from north in [0, 360)."""
    lon1r, lat1r, lon2r, lat2r = (np.radians(np.asarray(a, dtype=np.float64)) for a in (lon1, lat1, lon2, lat2))
    dlon = lon2r - lon1r
    x = np.sin(dlon) * np.cos(lat2r)
    y = np.cos(lat1r) * np.sin(lat2r) - np.sin(lat1r) * np.cos(lat2r) * np.cos(dlon)
    return np.mod(np.degrees(np.arctan2(x, y)), 360.0)


def signed_turn_deg(bearing_in: ArrayLike, bearing_out: ArrayLike) -> NDArray[np.float64]:
    """Signed change of heading in (-180, 180]: positive turns left (counter-clockwise), negative right."""
    delta = np.mod(np.asarray(bearing_in, dtype=np.float64) - np.asarray(bearing_out, dtype=np.float64), 360.0)
    # delta in [0, 360): a left turn decreases the clockwise bearing.
    return np.where(delta > 180.0, delta - 360.0, delta)


@dataclass(frozen=True)
class LocalProjection:
    """Equirectangular projection about (lon0, lat0): [lon, lat] degrees ↔ [east, north] metres. Accurate to
    well under 1 % within ~50 km of the centre — a city."""

    lon0: float
    lat0: float

    def to_xy(self, lonlat: ArrayLike) -> NDArray[np.float64]:
        """(..., 2) [lon, lat] → (..., 2) [east, north] metres."""
        points = np.asarray(lonlat, dtype=np.float64)
        x = np.radians(points[..., 0] - self.lon0) * EARTH_RADIUS_M * np.cos(np.radians(self.lat0))
        y = np.radians(points[..., 1] - self.lat0) * EARTH_RADIUS_M
        return np.stack([x, y], axis=-1)

    def to_lonlat(self, xy: ArrayLike) -> NDArray[np.float64]:
        """(..., 2) [east, north] metres → (..., 2) [lon, lat]."""
        points = np.asarray(xy, dtype=np.float64)
        lon = self.lon0 + np.degrees(points[..., 0] / (EARTH_RADIUS_M * np.cos(np.radians(self.lat0))))
        lat = self.lat0 + np.degrees(points[..., 1] / EARTH_RADIUS_M)
        return np.stack([lon, lat], axis=-1)


def offset_lonlat(
    lon0: float, lat0: float, east_m: ArrayLike, north_m: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Points at local east/north offsets (metres) from (lon0, lat0) (see ``LocalProjection``)."""
    lonlat = LocalProjection(lon0, lat0).to_lonlat(np.stack(np.broadcast_arrays(east_m, north_m), axis=-1))
    return lonlat[..., 0], lonlat[..., 1]


def points_in_polygon(points: ArrayLike, ring: ArrayLike) -> NDArray[np.bool_]:
    """(n,) whether each point (n, 2) lies inside the polygon ``ring`` (r, 2) — even-odd rule, same units
    (e.g. [lon, lat] for a small polygon); the ring may or may not repeat its first vertex."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    v = np.asarray(ring, dtype=np.float64).reshape(-1, 2)
    inside = np.zeros(p.shape[0], dtype=bool)
    x, y = p[:, 0], p[:, 1]
    for (x1, y1), (x2, y2) in zip(v, np.roll(v, -1, axis=0), strict=True):
        crosses = (y1 > y) != (y2 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            at = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
        inside ^= crosses & (x < at)
    return inside
