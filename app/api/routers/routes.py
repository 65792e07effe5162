"""GET /v1/routes and GET /v1/path-density."""

from __future__ import annotations

import time
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Query, Response
from pydantic import BaseModel, Field
from sqlalchemy.orm import Session

from app.api.deps import AppState, Caller, CallerDep, SessionDep, StateDep
from app.api.geometry import GeometryFormat, line_geometry, parse_lonlat, segment_feature, significant
from app.api.hot import fast_path
from app.api.routers.common import answer, weights_used, weights_used_if_any
from app.api.schemas import COORDINATE, NO_NUL, DurationsUsed, RouteOut, RoutesOut, Waypoint
from app.services.predictor import Resolved
from models.matching.endpoints import Endpoint, trimmed_polyline, trimmed_sum

router = APIRouter(prefix="/v1", tags=["routes"])

#: LON,LAT as decimal degrees (the ranges are checked too: a 400 names the coordinate)
Coordinate = Annotated[str, Field(description="LON,LAT", examples=["-8.6105,41.1496"], pattern=COORDINATE)]
Bearing = Annotated[
    int | None,
    Field(ge=0, le=359, description="direction of travel at this end, degrees clockwise from north (optional)"),
]


class TripEndsQuery(BaseModel):
    """The query of a trip between two coordinates (``/v1/routes``, ``/v1/path-density``): one model that
    FastAPI expands into the documented query parameters and that ``app.api.hot`` validates the same way.
    Parameters it does not know are ignored, as they always were."""

    origin: Coordinate
    destination: Coordinate
    user_id: Annotated[
        str, Field(min_length=1, max_length=200, pattern=NO_NUL, description="the user to personalise for")
    ]
    network: Annotated[str | None, Field(max_length=100, description="optional while one network is served")] = None
    origin_bearing: Bearing = None
    destination_bearing: Bearing = None
    bearing_range: Annotated[
        int, Field(ge=1, le=180, description="how far a road's heading may differ from a bearing")
    ] = 45


class RoutesQuery(TripEndsQuery):
    profile: Literal["personalized", "personalised", "fastest", "shortest"] = Field(
        default="personalized", description="personalized (or personalised), fastest or shortest"
    )
    alternatives: Annotated[int, Field(ge=1, le=5)] = 1
    geometry: GeometryFormat = "geojson"
    depart_at: Annotated[
        int | None,
        Field(ge=0, le=10**11, description="departure, epoch seconds (default: now): picks the time band"),
    ] = None


class PathDensityQuery(TripEndsQuery):
    min_probability: Annotated[float, Field(ge=0.0, le=1.0, description="omit segments visited less")] = 0.01


def _trip_ends(
    state: AppState, db: Session, who: Caller, q: TripEndsQuery, need_weights: bool = True
) -> tuple[Resolved, list[Endpoint], list[Endpoint]]:
    """What serves the user, and where on the road the origin and destination may be (each the coordinate's
    projection onto every segment near it, filtered by the bearing when one is given)."""
    who.act_for(q.user_id)
    start, end = parse_lonlat("origin", q.origin), parse_lonlat("destination", q.destination)
    resolved = state.predictor.registry.resolve(db, q.network, q.user_id, need_weights=need_weights)
    served = resolved.network
    spread = q.bearing_range
    return (
        resolved,
        served.endpoints("origin", *start, bearing=q.origin_bearing, bearing_range=spread),
        served.endpoints("destination", *end, bearing=q.destination_bearing, bearing_range=spread),
    )


def _waypoint(end: Endpoint) -> Waypoint:
    return Waypoint(
        location=(round(end.lonlat[0], 6), round(end.lonlat[1], 6)),
        segment_id=end.segment,
        distance_m=round(end.distance_m, 1),
    )


@router.get("/routes", response_model=RoutesOut)
@fast_path()
def routes(q: Annotated[RoutesQuery, Query()], state: StateDep, db: SessionDep, who: CallerDep) -> Response:
    """The profile's best route first (personalized: the most probable under the user's weights, or the
    group's or population's, as ``weights.scope`` says; fastest, shortest: the quickest, the shortest),
    then up to ``alternatives − 1`` others, each with its probability P(route | origin, destination) under
    those weights (fastest and shortest answer before any training, with no probabilities). The origin and the
    destination are points on the road: every segment near each coordinate (both directions of a street,
    parallel carriageways) is a candidate, and the profile's costs choose among them (the served weights
    also price how far each candidate lies from the coordinate); routes start and end at those points, and
    the waypoints are the points themselves."""
    profile = "personalized" if q.profile == "personalised" else q.profile
    resolved, origins, destinations = _trip_ends(state, db, who, q, need_weights=profile == "personalized")
    served = resolved.network
    times = state.predictor.registry.times(db, resolved)
    departure = int(time.time()) if q.depart_at is None else q.depart_at
    band = times.band(departure)
    mean_s, variance_s2 = times.moments(band)
    # The fastest profile on the band's times (its planner is built on first use: only when asked for).
    fastest = (times.fastest(band), mean_s) if profile == "fastest" else None
    chosen = state.predictor.routing.choose_endpoints(resolved, origins, destinations, profile, fastest)
    start, end = chosen.origin, chosen.destination
    found = state.predictor.routing.routes(resolved, chosen, profile, q.alternatives, fastest)
    net = served.network
    out = []
    for route, probability in found:
        duration = times.duration(
            trimmed_sum(net, mean_s, route.segments, start, end),
            trimmed_sum(net, variance_s2, route.segments, start, end),
        )
        out.append(
            RouteOut(
                geometry=line_geometry(trimmed_polyline(net, route.segments, start, end), q.geometry),
                distance_m=round(trimmed_sum(net, net.length_m, route.segments, start, end), 1),
                duration_s=round(duration.mean_s, 1),
                duration_interval_s=None
                if duration.interval_s is None
                else (round(duration.interval_s[0], 1), round(duration.interval_s[1], 1)),
                probability=None if probability is None else significant(probability),
                segments=[int(s) for s in route.segments],
            )
        )
    used = DurationsUsed(
        source=times.source,  # type: ignore[arg-type]
        travel_times_id=times.row_id,
        band=times.band_name(band),
        depart_at=departure,
    )
    return answer(
        RoutesOut(
            routes=out,
            waypoints=[_waypoint(start), _waypoint(end)],
            weights=weights_used_if_any(resolved),
            durations=used,
        )
    )


@router.get("/path-density")
def path_density(
    q: Annotated[PathDensityQuery, Query()], state: StateDep, db: SessionDep, who: CallerDep
) -> dict[str, Any]:
    """A GeoJSON FeatureCollection of the segments a trip origin → destination is expected to visit
    (``expected_visits`` per segment, seed Eq. 13), between the points on the road that the personalised
    route takes as its ends (as for ``/v1/routes``)."""
    resolved, origins, destinations = _trip_ends(state, db, who, q)
    ends = state.predictor.routing.choose_endpoints(resolved, origins, destinations, "personalized")
    o, g = ends.origin.segment, ends.destination.segment
    served = resolved.network
    visits = state.predictor.routing.path_density(resolved, o, g)
    shown = np.nonzero(visits >= max(q.min_probability, 1e-12))[0]
    shown = shown[np.argsort(-visits[shown])]
    features = [segment_feature(served.network, int(s), {"expected_visits": round(float(visits[s]), 6)}) for s in shown]
    return {
        "type": "FeatureCollection",
        "features": features,
        "properties": {"origin_segment": o, "destination_segment": g, **weights_used(resolved).model_dump()},
    }
