"""Route endpoints as a router takes them: a coordinate becomes a point on a segment, not a whole segment.

A requested origin or destination is projected onto every segment near it (``endpoint_candidates``): both
directions of a two-way street and parallel carriageways lie at almost the same distance, and the nearest is
the wrong one about as often as not. Like OSRM's phantom nodes on both edge directions, each candidate is a
point on its segment — an offset from the segment's start — and the route is chosen among all of them
(``best_route``): each candidate pays for its snap distance (a Gaussian position error, −log N(d; σ), in the
planner's cost units) and for the part of its segment actually driven — the rest of the origin segment after
the point, the destination segment only up to the point — so a route never starts with a U-turn to undo a
wrong direction. ``bearing`` keeps only candidates heading that way (±``bearing_range``), for callers who know
the direction of travel. Routes then start and end at the projected points (``trimmed_polyline``,
``trimmed_sum``).

Positions are local metres of the matcher's ``SegmentGeometryIndex``; offsets are metres along the segment
(the segment's haversine length scale).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from models.matching.candidates import SegmentGeometryIndex
from models.network.planning import NoRouteError, Route, RoutePlanner
from models.network.roads import RoadNetwork

#: Candidates are the segments within this many metres of the nearest one (both directions of a street, a
#: parallel carriageway), at most ``MAX_CANDIDATES`` of them.
CANDIDATE_TOLERANCE_M = 25.0
MAX_CANDIDATES = 6
#: Standard deviation of a requested coordinate's position error (m), for the snap price.
SNAP_SIGMA_M = 15.0


@dataclass(frozen=True)
class Endpoint:
    """A point on a segment: ``offset_m`` from the segment's start, ``distance_m`` from the requested
    coordinate, at ``lonlat`` (2,), where the segment heads ``bearing_deg`` (clockwise from north)."""

    segment: int
    offset_m: float
    distance_m: float
    lonlat: tuple[float, float]
    bearing_deg: float

    def share_after(self, network: RoadNetwork) -> float:
        """Share of the segment's length after the point (what an origin here still drives of it)."""
        length = float(network.length_m[self.segment])
        return 1.0 - self.offset_m / length if length > 0 else 0.0


@njit(cache=True, nogil=True)
def _fractions_of(lonlat: NDArray[np.float64], first: int, stop: int, out: NDArray[np.float64]) -> None:
    """``out`` (stop − first,) ← how far along the polyline ``lonlat[first:stop]`` each point lies, as a share
    of its length (local scale, Δlon·cos(lat) against Δlat: only ratios matter); evenly spaced when it has
    no length."""
    n = stop - first
    out[0] = 0.0
    for i in range(1, n):
        a, b = first + i - 1, first + i
        dx = (lonlat[b, 0] - lonlat[a, 0]) * math.cos(math.radians(lonlat[a, 1]))
        dy = lonlat[b, 1] - lonlat[a, 1]
        out[i] = out[i - 1] + math.hypot(dx, dy)
    total = out[n - 1]
    for i in range(n):
        out[i] = out[i] / total if total > 0 else i / (n - 1)


@njit(cache=True, nogil=True)
def _points_and_bearings(
    geometry_offsets: NDArray[np.int64],
    geometry_lonlat: NDArray[np.float64],
    length_m: NDArray[np.float64],
    segments: NDArray[np.int64],
    offsets_m: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """For k points given as (segment, metres from its start): their (k, 2) [lon, lat] on the segment's
    polyline and the (k,) bearing of the polyline's piece there (degrees clockwise from north, [0, 360);
    the formula of ``models.network.geo.initial_bearing_deg``). Offsets outside the segment are clamped."""
    k = segments.shape[0]
    points = np.empty((k, 2))
    bearings = np.empty(k)
    longest = 0
    for c in range(k):
        longest = max(longest, geometry_offsets[segments[c] + 1] - geometry_offsets[segments[c]])
    along = np.empty(longest)
    for c in range(k):
        s = segments[c]
        first, stop = geometry_offsets[s], geometry_offsets[s + 1]
        n = stop - first
        _fractions_of(geometry_lonlat, first, stop, along)
        length = length_m[s]
        target = 0.0 if length <= 0 else min(max(offsets_m[c] / length, 0.0), 1.0)
        piece = 0  # the last point at or before the target, at most the second to last
        while piece + 1 < n - 1 and along[piece + 1] <= target:
            piece += 1
        span = along[piece + 1] - along[piece]
        t = (target - along[piece]) / span if span > 0 else 0.0
        a, b = first + piece, first + piece + 1
        for j in range(2):
            points[c, j] = geometry_lonlat[a, j] + t * (geometry_lonlat[b, j] - geometry_lonlat[a, j])
        lon1, lat1 = math.radians(geometry_lonlat[a, 0]), math.radians(geometry_lonlat[a, 1])
        lon2, lat2 = math.radians(geometry_lonlat[b, 0]), math.radians(geometry_lonlat[b, 1])
        dlon = lon2 - lon1
        x = math.sin(dlon) * math.cos(lat2)
        y = math.cos(lat1) * math.sin(lat2) - math.sin(lat1) * math.cos(lat2) * math.cos(dlon)
        bearings[c] = math.degrees(math.atan2(x, y)) % 360.0
    return points, bearings


def points_and_bearings(
    network: RoadNetwork, segments: NDArray[np.int64], offsets_m: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(k, 2) [lon, lat] ``offsets_m`` (k,) metres along each of ``segments`` (k,), and the (k,) bearing of
    each segment there (degrees clockwise from north). Compiled: one call for all of them."""
    return _points_and_bearings(
        network.geometry_offsets,
        network.geometry_lonlat,
        network.length_m,
        np.ascontiguousarray(segments, dtype=np.int64),
        np.ascontiguousarray(offsets_m, dtype=np.float64),
    )


def endpoint_candidates(
    index: SegmentGeometryIndex,
    lon: float,
    lat: float,
    radius_m: float,
    *,
    bearing: float | None = None,
    bearing_range: float = 45.0,
    tolerance_m: float = CANDIDATE_TOLERANCE_M,
    limit: int = MAX_CANDIDATES,
) -> list[Endpoint]:
    """The points on segments within ``radius_m`` of (lon, lat) that an origin or destination may be:
    the nearest and every other within ``tolerance_m`` of it (closest first, at most ``limit``), each the
    coordinate's projection. With ``bearing``, only segments heading within ±``bearing_range`` degrees of
    it. Empty when no segment qualifies."""
    network = index.network
    xy = index.to_xy(np.array([lon, lat], dtype=np.float64))
    segments, offsets, distances, _ = index.candidates(xy, radius_m, max(4 * limit, 16))
    points, headings = points_and_bearings(network, segments, offsets)
    found: list[Endpoint] = []
    for segment, offset, distance, point, heading in zip(
        segments.tolist(), offsets.tolist(), distances.tolist(), points.tolist(), headings.tolist(), strict=True
    ):
        if found and distance > found[0].distance_m + tolerance_m:
            break  # the candidates come nearest first: none after this one is within the tolerance either
        if bearing is not None:
            difference = abs((heading - bearing + 180.0) % 360.0 - 180.0)
            if difference > bearing_range:
                continue
        found.append(Endpoint(segment, offset, distance, (point[0], point[1]), heading))
        if len(found) >= limit:
            break
    return found


def segment_costs(network: RoadNetwork, per_length_turn_cost: NDArray[np.float64]) -> NDArray[np.float64]:
    """(m,) the cost of driving the whole of each segment, from the (k,) per-length part of every turn's cost
    (e.g. of the per-km and per-minute features: ``models.network.features.PER_LENGTH``), which is the same for
    every turn into a segment."""
    cost = np.zeros(network.n_segments)
    cost[network.turn_targets] = per_length_turn_cost
    return cost


def snap_cost(distance_m: float, sigma_m: float = SNAP_SIGMA_M) -> float:
    """−log of a Gaussian position error of ``distance_m`` (up to a constant): d² / 2σ²."""
    return 0.5 * (distance_m / sigma_m) ** 2


@dataclass(frozen=True)
class EndpointRoute:
    """The chosen route and where on its first and last segments it starts and ends."""

    route: Route
    origin: Endpoint
    destination: Endpoint
    cost: float


def best_route(
    planner: RoutePlanner,
    origins: list[Endpoint],
    destinations: list[Endpoint],
    along_cost: NDArray[np.float64],
    *,
    snap_weight: float = 1.0,
) -> EndpointRoute:
    """The cheapest route over every pair of origin and destination candidates, pricing each pair as
    snap_weight·(snap cost of both) + (share of the origin segment after its point)·along_cost[o] + route
    cost − (share of the destination segment after its point)·along_cost[g]. ``along_cost`` (m,) is the
    per-length part of entering each segment (``segment_costs``); ``snap_weight`` converts the snap price
    into the planner's units (0 for a fixed profile: there the nearest point wins only by its route).
    On one segment, a destination ahead of the origin needs no turn."""
    if not origins or not destinations:
        raise NoRouteError("no candidate segments for the origin or the destination")
    network = planner.network
    best: EndpointRoute | None = None

    def consider(origin: Endpoint, destination: Endpoint) -> None:
        nonlocal best
        snap = snap_weight * (snap_cost(origin.distance_m) + snap_cost(destination.distance_m))
        o, g = origin.segment, destination.segment
        length_o = float(network.length_m[o])
        if o == g and destination.offset_m >= origin.offset_m:
            share = (destination.offset_m - origin.offset_m) / length_o if length_o > 0 else 0.0
            route = Route(np.array([o], dtype=np.int64), np.zeros(0, dtype=np.int64), 0.0)
            total = snap + share * float(along_cost[o])
        else:
            found = _loop_back(planner, o) if o == g else _route_or_none(planner, o, g)
            if found is None:
                return
            route = found
            total = (
                snap
                + origin.share_after(network) * float(along_cost[o])
                + route.cost
                - destination.share_after(network) * float(along_cost[g])
            )
        if best is None or total < best.cost:
            best = EndpointRoute(route, origin, destination, total)

    # A destination on an origin's segment (rare: a trip of a few metres, or one that comes back) is priced
    # against every origin one by one. For the others one search from every origin candidate at once (each
    # starting at its own price) stops as soon as the cheapest pair is certain.
    origin_segments = {o.segment for o in origins}
    for destination in destinations:
        if destination.segment in origin_segments:
            for origin in origins:
                consider(origin, destination)
    apart = [d for d in destinations if d.segment not in origin_segments]
    if apart:
        starts = np.array([o.segment for o in origins], dtype=np.int64)
        prices = np.array(
            [
                snap_weight * snap_cost(o.distance_m) + o.share_after(network) * float(along_cost[o.segment])
                for o in origins
            ]
        )
        ends = np.array([d.segment for d in apart], dtype=np.int64)
        end_prices = np.array(
            [
                snap_weight * snap_cost(d.distance_m) - d.share_after(network) * float(along_cost[d.segment])
                for d in apart
            ]
        )
        found = planner.cheapest_between(starts, prices, ends, end_prices)
        if found is not None:
            i, j, route = found
            total = float(prices[i] + route.cost + end_prices[j])
            if best is None or total < best.cost:
                best = EndpointRoute(route, origins[i], apart[j], total)
    if best is None:
        raise NoRouteError("no route joins any origin candidate to any destination candidate")
    return best


def _route_or_none(planner: RoutePlanner, origin: int, goal: int) -> Route | None:
    try:
        return planner.route(origin, goal)
    except NoRouteError:
        return None


def _loop_back(planner: RoutePlanner, segment: int) -> Route | None:
    """The cheapest way around back onto ``segment`` (for a destination behind the origin on it): at least
    one turn, then the cheapest route from where it leads."""
    network = planner.network
    best: Route | None = None
    for j in range(int(network.turn_offsets[segment]), int(network.turn_offsets[segment + 1])):
        rest = _route_or_none(planner, int(network.turn_targets[j]), segment)
        if rest is None:
            continue
        cost = float(planner.turn_cost[j]) + rest.cost
        if best is None or cost < best.cost:
            best = Route(
                np.concatenate([[segment], rest.segments]).astype(np.int64),
                np.concatenate([[j], rest.turns]).astype(np.int64),
                cost,
            )
    return best


def trimmed_polyline(network: RoadNetwork, segments: NDArray[np.int64], start: Endpoint, end: Endpoint) -> NDArray:
    """(p, 2) the route's geometry from the projected origin point to the projected destination point."""
    if segments.shape[0] == 1:
        segment = int(segments[0])
        line = network.geometry(segment)
        length = float(network.length_m[segment])
        low, high = (start.offset_m / length, end.offset_m / length) if length > 0 else (0.0, 0.0)
        fractions = _fractions(line)
        inside = line[(fractions > low) & (fractions < high)]
        return np.concatenate([np.array([start.lonlat]), inside, np.array([end.lonlat])])
    first = network.geometry(int(segments[0]))
    last = network.geometry(int(segments[-1]))
    length_first, length_last = float(network.length_m[segments[0]]), float(network.length_m[segments[-1]])
    after = start.offset_m / length_first if length_first > 0 else 0.0
    before = end.offset_m / length_last if length_last > 0 else 1.0
    # From the origin's point (each endpoint holds its point: ``endpoint_candidates`` placed it at its offset)
    # over the first segment's vertices after it, to the last segment's before the destination's point.
    head = np.concatenate([np.array([start.lonlat]), first[_fractions(first) > after]])
    tail = np.concatenate([last[_fractions(last) < before], np.array([end.lonlat])])
    middle = network.path_points(segments[:-1])[first.shape[0] :]  # the segments between, after the first
    return np.concatenate([head, middle, tail[1:]])


def _fractions(line: NDArray[np.float64]) -> NDArray[np.float64]:
    """(p,) how far along a [lon, lat] polyline (p, 2) each of its points lies, as a share of its length
    (``_fractions_of``: the shares ``points_and_bearings`` places its points by)."""
    out = np.empty(line.shape[0])
    _fractions_of(np.ascontiguousarray(line, dtype=np.float64), 0, line.shape[0], out)
    return out


def trimmed_sum(
    network: RoadNetwork, per_segment: NDArray[np.float64], segments: NDArray[np.int64], start: Endpoint, end: Endpoint
) -> float:
    """Σ of a per-segment quantity (length, travel time) over the route, counting only the driven share of
    its first and last segments."""
    first, last = int(segments[0]), int(segments[-1])
    if segments.shape[0] == 1:
        length = float(network.length_m[first])
        share = (end.offset_m - start.offset_m) / length if length > 0 else 0.0
        return max(share, 0.0) * float(per_segment[first])
    total = float(per_segment[segments].sum())
    total -= (1.0 - start.share_after(network)) * float(per_segment[first])
    total -= end.share_after(network) * float(per_segment[last])
    return total
