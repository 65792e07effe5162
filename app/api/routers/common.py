"""Helpers the routers share."""

from __future__ import annotations

from typing import Any

import numpy as np
from fastapi import Response
from numpy.typing import NDArray
from pydantic import BaseModel

from app.api.schemas import WeightsUsed
from app.db.tables import Trip
from app.services.predictor import Resolved, ServedNetwork


def answer(model: BaseModel) -> Response:
    """``model`` written as the JSON answer here. Given the model itself, FastAPI validates a sync handler's
    return value against the response model once more — on the thread pool, one more hop —
    before writing the same JSON. The decorator's ``response_model`` still documents the answer."""
    return Response(model.model_dump_json(), media_type="application/json")


def weights_used(resolved: Resolved) -> WeightsUsed:
    w = resolved.weights
    return WeightsUsed(
        id=w.weights_id,
        scope=resolved.served_from,  # type: ignore[arg-type]
        key=w.scope_key,
        fallback=resolved.fallback,  # type: ignore[arg-type]
    )


def weights_used_if_any(resolved: Resolved) -> WeightsUsed | None:
    """The weights that served a request, or None where the network has none yet (fastest and shortest)."""
    return None if resolved.weights_or_none is None else weights_used(resolved)


def valid_path(trip: Trip, served: ServedNetwork) -> NDArray[np.int64]:
    """The trip's matched path, without segments the served version lacks (one matched on an older one)."""
    path = np.asarray(trip.segment_path, dtype=np.int64)
    return path[(path >= 0) & (path < served.network.n_segments)]


def stored_trip_out(trip: Trip, network: str, served: ServedNetwork) -> dict[str, Any]:
    """A stored trip's ``StoredTripOut`` fields."""
    return {
        "trip_id": trip.id,
        "network": network,
        "external_id": trip.external_id,
        "source": trip.source,
        "started_at": trip.started_at.timestamp() if trip.started_at else None,
        "points": len(trip.points),
        "distance_m": round(float(served.network.length_m[valid_path(trip, served)].sum()), 1),
    }
