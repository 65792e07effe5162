"""Users, their groups and attributes."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.tables import (
    User,
)


def ensure_user(session: Session, *, external_id: str) -> User:
    """The user with this external id, created (in the default group) if new."""
    row = session.scalar(select(User).where(User.external_id == external_id))
    if row is None:
        row = User(external_id=external_id, group_key="default", attributes={})
        session.add(row)
        session.flush()
    return row


def user_known(session: Session, *, external_id: str) -> bool:
    """Whether the database has a user with this external id (their trips, live trips, keys or attributes)."""
    return session.scalar(select(User.id).where(User.external_id == external_id)) is not None


def upsert_users(session: Session, *, rows: Iterable[tuple[str, str, dict[str, Any]]]) -> tuple[int, int]:
    """(external id, group key, attributes) per user: created or updated. Returns (created, updated)."""
    created = updated = 0
    for external_id, group_key, attributes in rows:
        row = session.scalar(select(User).where(User.external_id == external_id))
        if row is None:
            session.add(User(external_id=external_id, group_key=group_key, attributes=attributes))
            created += 1
        else:
            row.group_key = group_key
            row.attributes = attributes
            updated += 1
    session.flush()
    return created, updated


def user_groups(session: Session, *, users: Sequence[str]) -> list[tuple[str, str]]:
    """(external id, group key) of the named users that exist."""
    if not users:
        return []
    query = select(User.external_id, User.group_key).where(User.external_id.in_(list(users)))
    return [(external_id, group) for external_id, group in session.execute(query)]


def user_attributes(session: Session) -> dict[str, dict[str, Any]]:
    """External id → attributes of every user that has any (``users import``), trips or not."""
    query = select(User.external_id, User.attributes)
    return {external_id: dict(attributes) for external_id, attributes in session.execute(query) if attributes}
