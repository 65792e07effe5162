"""Live trips: POST /v1/trips, POST /v1/trips/{id}/points, GET /v1/trips/{id}, POST /v1/trips/{id}/end.

Points are committed before the answer is computed, so a client that lost an answer can retry: a repeated
``seq`` is ignored. Trip state lives in the database; the predictor's per-trip cache only saves work.
"""

from __future__ import annotations

import uuid
from dataclasses import replace
from typing import Annotated, Any

from fastapi import APIRouter, Body, Query, Response, status

from app.api.deps import CallerDep, SessionDep, StateDep
from app.api.errors import ApiError, not_found
from app.api.geometry import path_geometry
from app.api.hot import fast_path
from app.api.routers.common import answer, stored_trip_out, valid_path, weights_used
from app.api.schemas import (
    LivePointsIn,
    MatchedOut,
    RemainingRoute,
    StoredTripOut,
    TripCreated,
    TripEndIn,
    TripIn,
    TripState,
    breaks_out,
    destinations_out,
    ending_out,
    next_turns_out,
)
from app.db import queries
from app.db.tables import Network
from app.services.live_trips import merge_points
from app.services.predictor import LiveUpdate, Resolved

router = APIRouter(prefix="/v1/trips", tags=["live trips"])


@router.post("", status_code=status.HTTP_201_CREATED, response_model=TripCreated)
def start_trip(body: TripIn, state: StateDep, db: SessionDep, who: CallerDep) -> TripCreated:
    """Start a live trip for a user; stream its points to ``/v1/trips/{trip_id}/points``."""
    who.act_for(body.user_id)
    network = state.predictor.registry.network_row(db, body.network)
    trip_id = str(uuid.uuid4())
    queries.create_live_trip(db, trip_id=trip_id, network_id=network.id, user=body.user_id)
    db.commit()
    return TripCreated(trip_id=trip_id)


def _trip(state: Any, db: Any, who: Any, trip_id: str) -> tuple[queries.FoundTrip, Network]:
    found = queries.get_live_trip(db, trip_id=trip_id)
    if not who.may_act_for(found.user):  # answered as for a trip that does not exist: ids of others stay unknown
        raise not_found(f"trip {trip_id} does not exist")
    return found, state.predictor.registry.network_row_by_id(db, found.network_id)


def _state(
    state: Any,
    db: Any,
    trip: queries.FoundTrip,
    network: Network,
    k: int,
    accepted: int = 0,
    ignored: int = 0,
    points: list[tuple[int, float, float, float]] | None = None,
    resolved: Resolved | None = None,
) -> TripState:
    if resolved is None:
        resolved = state.predictor.registry.resolve(db, network, trip.user)
    points = queries.live_points(db, trip_id=trip.id) if points is None else points
    update = LiveUpdate()
    if points and trip.status == "active":
        with state.predictor.live.lock(trip.id):
            update = state.predictor.live.update(db, resolved, trip.user, trip.id, points, k)
    route = update.route
    served = resolved.network
    remaining = None
    if route is not None:
        eta = update.etas.get(int(route.segments[-1]))
        remaining = RemainingRoute(
            segments=[int(s) for s in route.segments],
            geometry=path_geometry(served.network, route.segments, "geojson"),
            distance_m=round(float(served.network.length_m[route.segments].sum()), 1),
            duration_s=round(eta.mean_s, 1)
            if eta is not None
            else round(float(served.travel_time_s[route.segments].sum()), 1),
        )
    stored_trip = None
    if trip.status == "ended" and trip.stored_trip_id is not None:
        # What the end stored: the whole trip's match, shown in place of the live match.
        stored, name = queries.get_user_trip(db, user=trip.user, trip_id=trip.stored_trip_id)
        stored_trip = StoredTripOut(**stored_trip_out(stored, name, served))
        path = [int(s) for s in valid_path(stored, served)]
        update = replace(update, path=path, current_segment=path[-1] if path else None)
    return TripState(
        trip_id=trip.id,
        user_id=trip.user,
        network=network.name,
        status=trip.status,  # type: ignore[arg-type]
        points=len(points),
        accepted=accepted,
        ignored=ignored,
        matched=MatchedOut(
            segments=update.path, current_segment=update.current_segment, breaks=breaks_out(update.breaks)
        ),
        destinations=destinations_out(update.destinations, update.etas, float(points[-1][3]) if points else None),
        best_guess=update.best_guess,
        ending_soon=ending_out(update.ending_soon),
        next_turns=next_turns_out(update.next_turns),
        route=remaining,
        weights=weights_used(resolved),
        stored_trip_id=trip.stored_trip_id,
        stored_trip=stored_trip,
    )


@router.post("/{trip_id}/points", response_model=TripState)
@fast_path(prefetch=lambda db, path: queries.prefetch_live_trip(db, trip_id=path["trip_id"]))  # counter and trip
def add_points(trip_id: str, body: LivePointsIn, state: StateDep, db: SessionDep, who: CallerDep) -> Response:
    """Add points (any order, by ``seq``); answers with the top-k destinations and the most likely remaining
    route. Points are stored before the answer is computed; a repeated ``seq`` is ignored."""
    trip, network = _trip(state, db, who, trip_id)
    if trip.status != "active":
        raise ApiError(409, "TripEnded", f"trip {trip_id} has ended; start a new one")
    # What serves the trip, resolved before the points are stored: a refusal stores nothing.
    resolved = state.predictor.registry.resolve(db, network, trip.user)
    stored = state.predictor.live.points(db, trip_id, trip.points)
    incoming = [(p.seq, p.lon, p.lat, p.t) for p in body.points]
    ordered = merge_points(stored, incoming)  # refused (400) before anything is stored
    accepted, ignored = queries.add_live_points(db, trip_id=trip_id, points=incoming)
    db.commit()  # stored before the answer: a retry after a lost answer changes nothing
    return answer(_state(state, db, trip, network, body.k, accepted, ignored, ordered, resolved))


@router.get("/{trip_id}", response_model=TripState)
def get_trip(
    trip_id: str, state: StateDep, db: SessionDep, who: CallerDep, k: Annotated[int, Query(ge=1, le=50)] = 5
) -> Response:
    """The trip's points so far, its current predictions and status."""
    trip, network = _trip(state, db, who, trip_id)
    return answer(_state(state, db, trip, network, k, points=state.predictor.live.points(db, trip_id, trip.points)))


@router.post("/{trip_id}/end", response_model=TripState)
def end_trip(
    trip_id: str, state: StateDep, db: SessionDep, who: CallerDep, body: Annotated[TripEndIn | None, Body()] = None
) -> Response:
    """End the trip; with ``keep`` (default, also without a body) it is map-matched as a whole and stored for
    training."""
    body = body or TripEndIn()
    trip, network = _trip(state, db, who, trip_id)
    if trip.status == "ended":
        return answer(_state(state, db, trip, network, 5))
    stored_id = state.predictor.live.end(db, state.predictor.registry.network(network), network, trip, keep=body.keep)
    db.commit()
    return answer(_state(state, db, replace(trip, status="ended", stored_trip_id=stored_id), network, 5))
