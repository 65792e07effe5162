"""Helpers the routers share."""

from __future__ import annotations

from fastapi import Response
from pydantic import BaseModel

from app.api.schemas import WeightsUsed
from app.services.predictor import Resolved


def answer(model: BaseModel) -> Response:
    """``model`` written as the JSON answer here. Given the model itself, FastAPI validates a sync handler's
    return value against the response model once more — on the thread pool, one more hop —
    before writing the same JSON. The decorator's ``response_model`` still documents the answer."""
    return Response(model.model_dump_json(), media_type="application/json")


def weights_used(resolved: Resolved) -> WeightsUsed:
    w = resolved.weights
    return WeightsUsed(id=w.weights_id, scope=resolved.served_from, key=w.scope_key)  # type: ignore[arg-type]


def weights_used_if_any(resolved: Resolved) -> WeightsUsed | None:
    """The weights that served a request, or None where the network has none yet (fastest and shortest)."""
    return None if resolved.weights_or_none is None else weights_used(resolved)
