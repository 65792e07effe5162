"""Every request thread keeps a pooled connection; none is opened and closed per request (with
SQLAlchemy's default pool of five, the threads past five did so on every request: connect and SQLite's pragmas,
~13 % of the server's CPU per request under the live-trip load)."""

from __future__ import annotations

import threading

from fastapi.testclient import TestClient
from sqlalchemy import event, select

from app.api import create_app


def test_request_threads_reuse_their_pooled_connections(world):
    threads = 8
    app = create_app(world.settings(request_threads=threads))
    with TestClient(app):
        state = app.state.procab
        state.warmup.join(120)  # its own connection is not a request thread's
        engine = state.factory.kw["bind"]
        opened = []
        event.listen(engine, "connect", lambda *_: opened.append(1))
        barrier = threading.Barrier(threads)
        failed: list[BaseException] = []

        def request() -> None:
            try:
                rounds()
            except BaseException as exc:  # a thread's error would otherwise go unseen
                failed.append(exc)
                barrier.abort()

        def rounds() -> None:
            for _ in range(5):  # five rounds: every thread holds a connection at once, then all hand theirs back
                with state.factory() as db:
                    db.execute(select(1)).scalar_one()
                    barrier.wait(timeout=30)
                barrier.wait(timeout=30)

        workers = [threading.Thread(target=request) for _ in range(threads)]
        for worker in workers:
            worker.start()
        for worker in workers:
            worker.join()
        assert not failed, failed
        assert engine.pool.checkedout() == 0
        assert len(opened) <= threads, f"{len(opened)} connections opened for {threads} threads over 5 rounds"
