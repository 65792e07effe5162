"""Helpers the routers share."""

from __future__ import annotations

from app.api.schemas import WeightsUsed
from app.services.predictor import Resolved


def weights_used(resolved: Resolved) -> WeightsUsed:
    w = resolved.weights
    return WeightsUsed(id=w.weights_id, scope=resolved.served_from, key=w.scope_key)  # type: ignore[arg-type]


def weights_used_if_any(resolved: Resolved) -> WeightsUsed | None:
    """The weights that served a request, or None where the network has none yet (fastest and shortest)."""
    return None if resolved.weights_or_none is None else weights_used(resolved)
