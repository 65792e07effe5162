"""Helpers the routers share."""

from __future__ import annotations

from app.api.schemas import WeightsUsed
from app.services.predictor import Resolved


def weights_used(resolved: Resolved) -> WeightsUsed:
    w = resolved.weights
    return WeightsUsed(id=w.weights_id, scope=resolved.served_from, key=w.scope_key)  # type: ignore[arg-type]
