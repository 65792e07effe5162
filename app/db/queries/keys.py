"""API keys."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from sqlalchemy import bindparam, select
from sqlalchemy.orm import Session

from app.db.base import utc_now
from app.db.queries.common import NotFoundError
from app.db.queries.users import ensure_user
from app.db.tables import (
    ApiKey,
    User,
)


# -- API keys ----------------------------------------------------------------------------------------------------
def create_api_key(session: Session, *, digest: str, prefix: str, role: str, user: str | None, name: str) -> ApiKey:
    """Store a key's digest; a key bound to a user may act only for that user."""
    user_id = ensure_user(session, external_id=user).id if user is not None else None
    row = ApiKey(digest=digest, prefix=prefix, role=role, user_id=user_id, name=name)
    session.add(row)
    session.flush()
    return row


@dataclass(frozen=True)
class FoundKey:
    id: int
    role: str


#: The statements of every request's path, built once: a statement object keeps its compiled form and cache
#: key, so a request spends its time in the database, not in building SQL (``benchmarks.api``).
_FIND_KEY = (
    select(ApiKey.id, ApiKey.role, User.external_id)
    .outerjoin(User, User.id == ApiKey.user_id)
    .where(ApiKey.digest == bindparam("digest"), ApiKey.revoked_at.is_(None))
)


def find_api_key(session: Session, *, digest: str) -> tuple[FoundKey, str | None] | None:
    """The live key with this digest (its id and role) and the external id of the user it is bound to."""
    found = session.execute(_FIND_KEY, {"digest": digest}).first()
    return None if found is None else (FoundKey(found[0], found[1]), found[2])


def revoke_api_key(session: Session, *, key_id: int) -> None:
    row = session.get(ApiKey, key_id)
    if row is None:
        raise NotFoundError(f"key {key_id} does not exist")
    row.revoked_at = utc_now()


def revoke_keys_named(session: Session, *, names: Sequence[str]) -> int:
    """Revoke every live key with one of these names; returns how many."""
    rows = session.scalars(select(ApiKey).where(ApiKey.name.in_(list(names)), ApiKey.revoked_at.is_(None))).all()
    now = utc_now()
    for row in rows:
        row.revoked_at = now
    session.flush()
    return len(rows)
