"""Incidents (admin key): closures and slowdowns that change served routes, durations and live predictions at
once, without retraining, and expire by themselves (``models.timing.incidents``)."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Path, Query, Response, status
from sqlalchemy import select

from app.api.deps import AdminDep, SessionDep, StateDep
from app.api.errors import invalid, not_found
from app.api.schemas import (
    MAX_INCIDENT_S,
    IncidentIn,
    IncidentOut,
    IncidentsOut,
    NetworkName,
    SegmentsArea,
    SlowdownIn,
)
from app.db import queries
from app.db.base import utc_now
from app.db.tables import Incident, Network
from models.network.geo import points_in_polygon

router = APIRouter(prefix="/v1/admin/incidents", tags=["admin"])
RowId = Annotated[int, Path(ge=1, le=2**31 - 1)]


def _out(row: Incident, network: str, now: datetime) -> IncidentOut:
    return IncidentOut(
        id=row.id,
        network=network,
        kind=row.kind,  # type: ignore[arg-type]
        factor=row.factor,
        segments=list(row.segments),
        starts_at=row.starts_at.timestamp(),
        ends_at=row.ends_at.timestamp(),
        active=row.starts_at <= now < row.ends_at,
        description=row.description,
        created_at=row.created_at.timestamp(),
    )


@router.post("", status_code=status.HTTP_201_CREATED, response_model=IncidentOut)
def create_incident(body: IncidentIn, state: StateDep, db: SessionDep, _: AdminDep) -> IncidentOut:
    """Close or slow segments (listed, or every one whose midpoint lies in a polygon) from ``starts_at``
    (default now) until ``ends_at``; the next request is served with it."""
    network = state.predictor.registry.network_row(db, body.network)
    served = state.predictor.registry.network(network)
    n = served.network.n_segments
    now = utc_now()
    starts = now if body.starts_at is None else datetime.fromtimestamp(body.starts_at, UTC)
    ends = datetime.fromtimestamp(body.ends_at, UTC)
    if ends <= starts:
        raise invalid("ends_at", "must be after starts_at (or after now when starts_at is not given)")
    if (ends - starts).total_seconds() > MAX_INCIDENT_S:
        raise invalid("ends_at", f"an incident lasts at most {MAX_INCIDENT_S // 86400} days; renew it after")
    if isinstance(body.where, SegmentsArea):
        unknown = sorted({s for s in body.where.segments if s >= n})
        if unknown:
            shown = ", ".join(map(str, unknown[:5]))
            raise invalid("where.segments", f"network {network.name} has segments 0..{n - 1}; not {shown}")
        segments = sorted(set(body.where.segments))
    else:
        inside = points_in_polygon(served.segments.lonlat, np.asarray(body.where.polygon))  # segment midpoints
        segments = np.flatnonzero(inside).tolist()
        if not segments:
            raise invalid("where.polygon", f"no segment of network {network.name} has its midpoint inside it")
    row = queries.add_incident(
        db,
        network_id=network.id,
        kind=body.kind,
        factor=body.factor if isinstance(body, SlowdownIn) else 1.0,
        segments=segments,
        starts_at=starts,
        ends_at=ends,
        description=body.description,
    )
    db.commit()
    return _out(row, network.name, now)


@router.get("", response_model=IncidentsOut)
def list_incidents(
    db: SessionDep,
    _: AdminDep,
    network: Annotated[NetworkName | None, Query()] = None,
    include_ended: Annotated[bool, Query(description="also those that have ended")] = False,
    limit: Annotated[int, Query(ge=1, le=500)] = 100,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1)] = 0,
) -> IncidentsOut:
    """Incidents, newest first: those not yet ended (in force or scheduled), or all with ``include_ended``."""
    now = utc_now()
    network_id = None if network is None else queries.get_network(db, name=network).id
    rows = queries.list_incidents(
        db, network_id=network_id, at=None if include_ended else now, limit=limit + 1, offset=offset
    )
    names = {row.id: row.name for row in db.scalars(select(Network))}
    shown = rows[:limit]
    return IncidentsOut(
        incidents=[_out(r, names.get(r.network_id, ""), now) for r in shown],
        next_offset=offset + limit if len(rows) > limit else None,
    )


@router.get("/{incident_id}", response_model=IncidentOut)
def get_incident(incident_id: RowId, db: SessionDep, _: AdminDep) -> IncidentOut:
    row = db.get(Incident, incident_id)
    if row is None:
        raise not_found(f"incident {incident_id} does not exist")
    network = db.get(Network, row.network_id)
    return _out(row, network.name if network else "", utc_now())


@router.delete("/{incident_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_incident(incident_id: RowId, db: SessionDep, _: AdminDep) -> Response:
    """Remove an incident (ended or not): served without it from the next request."""
    row = db.get(Incident, incident_id)
    if row is None:
        raise not_found(f"incident {incident_id} does not exist")
    db.delete(row)
    db.commit()
    return Response(status_code=status.HTTP_204_NO_CONTENT)
