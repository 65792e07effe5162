"""Registered networks."""

from __future__ import annotations

from collections.abc import Sequence

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.queries.common import NotFoundError
from app.db.tables import (
    Network,
)


def register_network(
    session: Session,
    *,
    name: str,
    version: str,
    artifact: str,
    feature_names: Sequence[str],
    feature_set_version: int,
    n_segments: int,
    n_turns: int,
) -> Network:
    """The row for (name, version), created if new."""
    row = session.scalar(select(Network).where(Network.name == name, Network.version == version))
    if row is None:
        row = Network(
            name=name,
            version=version,
            artifact=artifact,
            feature_names=list(feature_names),
            feature_set_version=feature_set_version,
            n_segments=n_segments,
            n_turns=n_turns,
        )
        session.add(row)
        session.flush()
    return row


def get_network(session: Session, *, name: str, version: str | None = None) -> Network:
    """The row for (name, version); without a version, the newest registered one."""
    query = select(Network).where(Network.name == name)
    if version is not None:
        query = query.where(Network.version == version)
    row = session.scalar(query.order_by(Network.id.desc()).limit(1))
    if row is None:
        raise NotFoundError(f"network {name!r}" + (f" version {version}" if version else "") + " is not registered")
    return row
