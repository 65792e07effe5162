"""Incidents: closures and slowdowns in force."""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime

from sqlalchemy import bindparam, select
from sqlalchemy.orm import Session

from app.db.tables import (
    Incident,
)


def add_incident(
    session: Session,
    *,
    network_id: int,
    kind: str,
    factor: float,
    segments: Sequence[int],
    starts_at: datetime,
    ends_at: datetime,
    description: str = "",
) -> Incident:
    row = Incident(
        network_id=network_id,
        kind=kind,
        factor=factor,
        segments=[int(s) for s in segments],
        starts_at=starts_at,
        ends_at=ends_at,
        description=description,
    )
    session.add(row)
    session.flush()
    return row


_OPEN_INCIDENTS = (
    select(Incident.id, Incident.starts_at, Incident.ends_at)
    .where(Incident.network_id == bindparam("network_id"), Incident.ends_at > bindparam("at"))
    .order_by(Incident.id)
)


def open_incidents(session: Session, *, network_id: int, at: datetime) -> list[tuple[int, datetime, datetime]]:
    """(id, starts_at, ends_at) of the network's incidents not yet ended at ``at`` (in force or still to
    come), oldest first: serving keeps them until one of them changes and picks those in force by time."""
    rows = session.execute(_OPEN_INCIDENTS, {"network_id": network_id, "at": at}).all()
    return [(int(i), starts, ends) for i, starts, ends in rows]


def incidents_by_id(session: Session, *, ids: Sequence[int]) -> list[Incident]:
    return list(session.scalars(select(Incident).where(Incident.id.in_(list(ids))).order_by(Incident.id)))


def list_incidents(
    session: Session, *, network_id: int | None = None, at: datetime | None = None, limit: int = 100, offset: int = 0
) -> list[Incident]:
    """Incidents, newest first; with ``at``, only those not yet ended then."""
    query = select(Incident).order_by(Incident.id.desc()).limit(limit).offset(offset)
    if network_id is not None:
        query = query.where(Incident.network_id == network_id)
    if at is not None:
        query = query.where(Incident.ends_at > at)
    return list(session.scalars(query))
