"""What a request is resolved from, cached in the process and checked by one counter per transaction.

Every request resolves its API key, the weights row that serves its user, the network's travel-time model
and its incidents from rows that change only when someone writes them (a key revoked, a training activated,
a model built, an incident added). Database triggers (migration 0009) raise ``serving_generation.value`` in
the writer's own transaction on every insert, update and delete of those tables, so a reader that sees the
same value sees the same rows: lookups are kept per value, and a request costs one indexed read of the
counter instead of a query per lookup. Another process's commit raises it for every process at once.

The counter is read once per transaction of a session and forgotten at its end and at the session's own
flushes (a write in the same transaction may have raised it).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Hashable
from typing import TypeVar

from sqlalchemy import event, select
from sqlalchemy.orm import Session

from app.db.tables import ServingGeneration

V = TypeVar("V")

_KEY = "procab.serving_generation"
_READ = select(ServingGeneration.__table__.c.value).where(ServingGeneration.__table__.c.id == 1)


def current(session: Session) -> int:
    """The counter as this session's transaction sees it (read once per transaction)."""
    found = session.info.get(_KEY)
    if found is None:
        found = int(session.execute(_READ).scalar_one())
        session.info[_KEY] = found
    return int(found)


def remember(session: Session, value: int) -> None:
    """The counter as a statement of this transaction read it along with something else (the first read of
    the transaction: nothing written in it yet could have raised it)."""
    session.info.setdefault(_KEY, int(value))


#: ``session.info`` keys that hold what a transaction read, dropped with it: the counter, and what
#: ``transaction_scoped`` adds (a read made along with it, such as ``queries.prefetch_live_trip``'s trip)
_TRANSACTION_KEYS = [_KEY]


def transaction_scoped(key: str) -> str:
    """Have ``session.info[key]`` forgotten whenever the counter is (a flush, a commit, a rollback)."""
    if key not in _TRANSACTION_KEYS:
        _TRANSACTION_KEYS.append(key)
    return key


def _forget(session: Session, *_: object) -> None:
    for key in _TRANSACTION_KEYS:
        session.info.pop(key, None)


for _name in ("after_flush", "after_commit", "after_rollback", "after_soft_rollback"):
    event.listen(Session, _name, _forget)


class GenerationCache:
    """Values computed from the watched tables, valid while the counter keeps the value they were read
    under. Thread-safe. A request that sees a newer value starts a fresh generation; one that sees an older
    value (its transaction began before a commit another thread has seen) computes without storing."""

    def __init__(self, capacity: int = 100_000) -> None:
        self.capacity = capacity
        self.generation = -1
        self._items: dict[Hashable, object] = {}
        self._lock = threading.Lock()

    def get(self, session: Session, key: Hashable, load: Callable[[], V], *, keep_none: bool = True) -> V:
        """The cached value of ``key`` under the session's generation, else ``load()`` (stored when the
        generation is the newest seen and the cache has room; with ``keep_none=False`` a None is not stored —
        unknown API keys sent at random must not fill it). ``load`` runs in the caller's session."""
        generation = current(session)
        with self._lock:
            if generation > self.generation:
                self.generation, self._items = generation, {}
            if generation == self.generation and key in self._items:
                return self._items[key]  # type: ignore[return-value]
        value = load()
        with self._lock:
            if (keep_none or value is not None) and generation == self.generation and len(self._items) < self.capacity:
                self._items[key] = value
        return value

    def __len__(self) -> int:
        return len(self._items)
