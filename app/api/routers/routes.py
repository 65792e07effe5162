"""GET /v1/routes and GET /v1/path-density."""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Query
from sqlalchemy.orm import Session

from app.api.deps import AppState, Caller, CallerDep, SessionDep, StateDep
from app.api.geometry import GeometryFormat, parse_lonlat, path_geometry, segment_feature
from app.api.routers.common import weights_used
from app.api.schemas import RouteOut, RoutesOut, Waypoint
from app.services.predictor import Resolved

router = APIRouter(prefix="/v1", tags=["routes"])

Coordinate = Annotated[str, Query(description="LON,LAT", examples=["-8.6105,41.1496"])]
User = Annotated[str, Query(min_length=1, max_length=200, description="the user to personalise for")]
NetworkQuery = Annotated[str | None, Query(max_length=100, description="optional while one network is served")]


def _trip_ends(
    state: AppState, db: Session, who: Caller, origin: str, destination: str, user_id: str, network: str | None
) -> tuple[Resolved, int, int]:
    """What serves the user, and the segments nearest to the origin and destination."""
    who.act_for(user_id)
    start, end = parse_lonlat("origin", origin), parse_lonlat("destination", destination)
    resolved = state.predictor.resolve(db, network, user_id)
    served = resolved.network
    return resolved, served.snap("origin", *start), served.snap("destination", *end)


@router.get("/routes", response_model=RoutesOut)
def routes(
    state: StateDep,
    db: SessionDep,
    who: CallerDep,
    origin: Coordinate,
    destination: Coordinate,
    user_id: User,
    network: NetworkQuery = None,
    profile: Literal["personalized", "fastest", "shortest"] = "personalized",
    alternatives: Annotated[int, Query(ge=1, le=5)] = 1,
    geometry: GeometryFormat = "geojson",
) -> RoutesOut:
    """The most probable routes first, under the user's weights (or the group's or population's, as
    ``weights.scope`` says), each with its probability P(route | origin, destination)."""
    resolved, o, g = _trip_ends(state, db, who, origin, destination, user_id, network)
    served = resolved.network
    found = state.predictor.routes(resolved, o, g, profile, alternatives)
    net = served.network
    out = [
        RouteOut(
            geometry=path_geometry(net, route.segments, geometry),
            distance_m=float(net.length_m[route.segments].sum()),
            duration_s=float(served.travel_time_s[route.segments].sum()),
            probability=probability,
            segments=[int(s) for s in route.segments],
        )
        for route, probability in found
    ]
    waypoints = [
        Waypoint(location=tuple(float(v) for v in served.segments.lonlat[s]), segment_id=s)  # type: ignore[arg-type]
        for s in (o, g)
    ]
    return RoutesOut(routes=out, waypoints=waypoints, weights=weights_used(resolved))


@router.get("/path-density")
def path_density(
    state: StateDep,
    db: SessionDep,
    who: CallerDep,
    origin: Coordinate,
    destination: Coordinate,
    user_id: User,
    network: NetworkQuery = None,
    min_probability: Annotated[float, Query(ge=0.0, le=1.0, description="omit segments visited less")] = 0.01,
) -> dict[str, Any]:
    """A GeoJSON FeatureCollection of the segments a trip origin → destination is expected to visit
    (``expected_visits`` per segment, seed Eq. 13)."""
    resolved, o, g = _trip_ends(state, db, who, origin, destination, user_id, network)
    served = resolved.network
    visits = state.predictor.path_density(resolved, o, g)
    chosen = np.nonzero(visits >= max(min_probability, 1e-12))[0]
    chosen = chosen[np.argsort(-visits[chosen])]
    features = [
        segment_feature(served.network, int(s), {"expected_visits": round(float(visits[s]), 6)}) for s in chosen
    ]
    return {
        "type": "FeatureCollection",
        "features": features,
        "properties": {"origin_segment": o, "destination_segment": g, **weights_used(resolved).model_dump()},
    }
