"""Errors and constants every kind of record shares."""

from __future__ import annotations

from datetime import timedelta

from models.errors import ProcabError

#: a running job whose heartbeat is older than this has lost its worker
STALE_AFTER = timedelta(seconds=60)


class NotFoundError(ProcabError):
    """A row the caller named does not exist."""


class ScopeBusyError(ProcabError):
    """Another training job on the same network and scope is queued or running."""
