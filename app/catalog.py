"""The link between network artifacts on disk and their rows in the database."""

from __future__ import annotations

from pathlib import Path

from sqlalchemy.orm import Session

from app.db import queries
from app.db.tables import Network
from app.io.artifacts import read_metadata, validate_name


def register_current_network(session: Session, data_dir: Path, name: str) -> Network:
    """The database row of the current version of stored network ``name``, registered if new."""
    metadata = read_metadata(data_dir, validate_name(name))
    version = metadata["version"]
    return queries.register_network(
        session,
        name=name,
        version=version,
        artifact=f"networks/{name}/{version}.npz",
        feature_names=metadata["feature_names"],
        feature_set_version=metadata["feature_set_version"],
        n_segments=metadata["segments"],
        n_turns=metadata["turns"],
    )
