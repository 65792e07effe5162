"""API keys: 256-bit random tokens, stored only as SHA-256 digests."""

from __future__ import annotations

import hashlib
import secrets

from sqlalchemy.orm import Session

from app.db import queries

PREFIX = "pk_"


def digest_of(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def new_key(session: Session, *, role: str, user: str | None = None, name: str = "") -> tuple[str, int]:
    """Create a key; returns (the key — shown once, never stored — and its id)."""
    if role not in ("admin", "client"):
        raise ValueError(f"role must be admin or client, not {role!r}")
    key = PREFIX + secrets.token_urlsafe(32)
    row = queries.create_api_key(session, digest=digest_of(key), prefix=key[:10], role=role, user=user, name=name)
    return key, row.id
