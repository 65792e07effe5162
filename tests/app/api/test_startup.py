"""What start-up made is frozen out of the cyclic collector's reach once the app is ready (a full collection
would walk every object start-up made, pausing every thread, in the middle of requests), and handed back at
shutdown."""

from __future__ import annotations

import gc
import time

from fastapi.testclient import TestClient

from app.api import create_app


def test_start_up_objects_are_frozen_while_serving_and_collectable_after(world):
    gc.unfreeze()
    app = create_app(world.settings())
    with TestClient(app) as client:
        assert client.get("/healthz").status_code == 200
        deadline = time.monotonic() + 120
        while client.get("/readyz").status_code != 200 and time.monotonic() < deadline:
            time.sleep(0.1)
        frozen = gc.get_freeze_count()
        assert frozen > 0.9 * (frozen + len(gc.get_objects()))  # nearly everything alive is frozen
        started = time.perf_counter()
        gc.collect()
        walked = len(gc.get_objects())
        assert walked < frozen / 5, (walked, frozen, time.perf_counter() - started)
    assert gc.get_freeze_count() == 0
