"""Users: who is stored, their trips and their weights in words (the map page reads these), and
DELETE /v1/users/{user_id} (remove a user and everything stored about them)."""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Path, Query

from app.api.deps import CallerDep, SessionDep, StateDep
from app.api.errors import not_found
from app.api.geometry import path_geometry, significant
from app.api.routers.common import stored_trip_out, valid_path, weights_used
from app.api.schemas import (
    DriverTypeOut,
    FeatureWeight,
    NetworkName,
    StoredTripDetail,
    StoredTripOut,
    StoredTripsOut,
    UserOut,
    UsersOut,
    UserTypeOut,
    WeightsExplainedOut,
)
from app.db import queries
from app.services.explain import explain
from models.maxent.driver_types import type_posterior

router = APIRouter(prefix="/v1/users", tags=["users"])

UserPath = Annotated[str, Path(min_length=1, max_length=200)]
Limit = Annotated[int, Query(ge=1, le=500)]
Offset = Annotated[int, Query(ge=0, le=2**31 - 1)]


@router.get("", response_model=UsersOut)
def list_users(db: SessionDep, who: CallerDep, limit: Limit = 100, offset: Offset = 0) -> UsersOut:
    """Stored users by id, with their group and trip count: all of them for an admin key (or a client key
    bound to no user), only its own user for a key bound to one."""
    only = None if who.role == "admin" or who.user is None else who.user
    rows = queries.list_users(db, only=only, limit=limit + 1, offset=offset)
    return UsersOut(
        users=[UserOut(user_id=u, group=g, trips=n) for u, g, n in rows[:limit]],
        next_offset=offset + limit if len(rows) > limit else None,
    )


@router.get("/{user_id}/trips", response_model=StoredTripsOut)
def list_trips(
    user_id: UserPath,
    state: StateDep,
    db: SessionDep,
    who: CallerDep,
    network: Annotated[NetworkName | None, Query()] = None,
    limit: Limit = 50,
    offset: Offset = 0,
) -> StoredTripsOut:
    """A user's stored trips, newest first (an admin key, or the user's own)."""
    who.act_for(user_id)
    network_id = None if network is None else queries.get_network(db, name=network).id
    rows = queries.list_user_trips(db, user=user_id, network_id=network_id, limit=limit + 1, offset=offset)
    served = {
        name: state.predictor.registry.network(queries.get_network(db, name=name)) for name in {n for _, n in rows}
    }
    return StoredTripsOut(
        trips=[StoredTripOut(**stored_trip_out(trip, name, served[name])) for trip, name in rows[:limit]],
        next_offset=offset + limit if len(rows) > limit else None,
    )


@router.get("/{user_id}/trips/{trip_id}", response_model=StoredTripDetail)
def get_trip(
    user_id: UserPath,
    trip_id: Annotated[int, Path(ge=1, le=2**31 - 1)],
    state: StateDep,
    db: SessionDep,
    who: CallerDep,
) -> StoredTripDetail:
    """One stored trip: its recorded points and its matched path (to replay it on the map page)."""
    who.act_for(user_id)
    trip, network = queries.get_user_trip(db, user=user_id, trip_id=trip_id)
    served = state.predictor.registry.network(queries.get_network(db, name=network))
    path = valid_path(trip, served)
    coordinates = [
        (round(float(p[0]), 6), round(float(p[1]), 6), None if len(p) < 3 or p[2] is None else float(p[2]))
        for p in trip.points
    ]
    return StoredTripDetail(
        **stored_trip_out(trip, network, served),
        coordinates=coordinates,
        segments=[int(s) for s in path],
        geometry=path_geometry(served.network, path, "geojson"),
    )


@router.get("/{user_id}/weights", response_model=WeightsExplainedOut)
def explained_weights(
    user_id: UserPath,
    state: StateDep,
    db: SessionDep,
    who: CallerDep,
    network: Annotated[NetworkName | None, Query()] = None,
) -> WeightsExplainedOut:
    """The weights that serve the user (theirs, their group's or the population's) next to the population's,
    each as seconds of driving per unit in words ("avoids left turns: 40 s each"): a path's probability is
    ∝ exp(θ·f), so 60 θ_k / θ_time_min is what one unit of feature k costs in seconds of driving."""
    who.act_for(user_id)
    row = state.predictor.registry.network_row(db, network)
    resolved = state.predictor.registry.resolve(db, row, user_id)
    population_row, _ = queries.weights_for_user(db, network_id=row.id, user=None)
    active = queries.active_weights(db, network_id=row.id)
    population = active.get(("population", ""), population_row)
    names = list(resolved.network.graph.feature_names)
    mine = explain(names, list(resolved.weights.theta))
    theirs = {e.feature: e for e in explain(list(population.feature_names), list(population.theta))}
    return WeightsExplainedOut(
        user_id=user_id,
        network=row.name,
        weights=weights_used(resolved),
        population_id=population.id,
        features=[
            FeatureWeight(
                feature=e.feature,
                what=e.what,
                theta=round(e.theta, 6),
                population_theta=round(theirs[e.feature].theta, 6) if e.feature in theirs else 0.0,
                seconds=e.seconds,
                population_seconds=theirs[e.feature].seconds if e.feature in theirs else None,
                words=e.words,
            )
            for e in mine
        ],
    )


@router.get("/{user_id}/type", response_model=UserTypeOut)
def driver_type(
    user_id: UserPath,
    state: StateDep,
    db: SessionDep,
    who: CallerDep,
    network: Annotated[NetworkName | None, Query()] = None,
) -> UserTypeOut:
    """The user's posterior over the latent driver types of the last training with ``types``
    (``procab train --types K``): P(type k | trips) ∝ π_k Π_i P(ζ_i | θ_k), over every trip of theirs stored
    now — so it follows a new driver from their first trip on, without retraining (an admin key, or the
    user's own)."""
    who.act_for(user_id)
    row = state.predictor.registry.network_row(db, network)
    active = queries.active_weights(db, network_id=row.id)
    rows = sorted((w for (scope, _), w in active.items() if scope == "type"), key=lambda w: w.scope_key)
    if not rows:
        raise not_found(f"no driver types are trained on {row.name} (procab train --types K)")
    stored = queries.training_trips(db, network_id=row.id, users=[user_id])
    log_prior = np.log(np.array([max(float(w.metrics.get("mixing_weight", 0.0)), 1e-12) for w in rows]))
    log_prior -= np.logaddexp.reduce(log_prior)
    paths = [np.asarray(t.segment_path, dtype=np.int64) for t in stored]
    log_likelihood = state.predictor.registry.type_log_likelihoods(
        db, state.predictor.registry.network(row), rows, paths
    )[None, :]
    posterior, _ = type_posterior(log_likelihood, log_prior)
    return UserTypeOut(
        user_id=user_id,
        network=row.name,
        trips=len(stored),
        most_probable=rows[int(posterior[0].argmax())].scope_key if stored else None,
        types=[
            DriverTypeOut(
                type=w.scope_key,
                weights_id=w.id,
                prior=round(float(np.exp(log_prior[k])), 6),
                probability=significant(float(posterior[0, k])),
            )
            for k, w in enumerate(rows)
        ],
    )


@router.delete("/{user_id}", tags=["privacy"])
def delete_user(user_id: UserPath, state: StateDep, db: SessionDep, who: CallerDep) -> dict[str, Any]:
    """Delete the user's trips, live trips and their points, user-scope weights and bound API keys, in one
    transaction (an admin key, or the user's own). Every API process stops serving them at once: which
    weights serve a user and the destination priors are read from the database per request; this process
    also drops what it cached."""
    who.act_for(user_id)
    removed = queries.delete_user(db, user=user_id)
    db.commit()
    state.predictor.forget_user(removed["weights_ids"], removed["live_trip_ids"])
    return {"user_id": user_id, "deleted": removed["deleted"]}
