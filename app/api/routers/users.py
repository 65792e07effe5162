"""DELETE /v1/users/{user_id}: remove a user and everything stored about them."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path

from app.api.deps import CallerDep, SessionDep, StateDep
from app.db import queries

router = APIRouter(prefix="/v1/users", tags=["privacy"])


@router.delete("/{user_id}")
def delete_user(
    user_id: Annotated[str, Path(min_length=1, max_length=200)], state: StateDep, db: SessionDep, who: CallerDep
) -> dict[str, Any]:
    """Delete the user's trips, live trips and their points, user-scope weights and bound API keys, in one
    transaction (an admin key, or the user's own). Every API process stops serving them at once: which
    weights serve a user and the destination priors are read from the database per request; this process
    also drops what it cached."""
    who.act_for(user_id)
    removed = queries.delete_user(db, user=user_id)
    db.commit()
    state.predictor.forget_user(removed["weights_ids"], removed["live_trip_ids"])
    return {"user_id": user_id, "deleted": removed["deleted"]}
