"""A server with many networks: start-up warms them in the background while /healthz answers from the event
loop, /readyz reports what is loaded and loading and says ready once they are, /v1/networks lists them without
loading any, each network is loaded once per process, and one that does not fit beside the networks in use is
a 503 naming the setting — never reloaded on every request."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.api import create_app
from app.auth import new_key
from app.catalog import register_current_network
from app.db.engine import make_engine, session_factory, transaction
from app.db.migrate import upgrade
from app.io.artifacts import save_network
from app.services.registry import Registry
from app.settings import get_settings
from models.network.synthetic import synthetic_city

CITIES = 12


@pytest.fixture(scope="module")
def cities(tmp_path_factory):
    """Twelve small cities (~300 segments each) registered in a fresh SQLite database, and an admin key."""
    data_dir = tmp_path_factory.mktemp("cities")
    url = f"sqlite:///{data_dir / 'procab.db'}"
    upgrade(url)
    factory = session_factory(make_engine(url))
    centres = []
    with transaction(factory) as session:
        for i in range(CITIES):
            centre = (-8.6 + 0.2 * i, 41.15)
            network, _ = synthetic_city(300, np.random.default_rng(i), centre=centre)
            save_network(data_dir, f"city-{i}", network)
            register_current_network(session, data_dir, f"city-{i}")
            centres.append(centre)
        key, _ = new_key(session, role="admin")
    return data_dir, url, key, centres


def _settings(cities, **overrides):
    data_dir, url, _, _ = cities
    return get_settings(data_dir=data_dir, database_url=url, embedded_worker=False, rate_limit_per_s=1e9,
                        rate_limit_burst=1e9, **overrides)  # fmt: skip


def _route(client, key, centre, name):
    lon, lat = centre
    query = (
        f"origin={lon - 0.004},{lat - 0.004}&destination={lon + 0.004},{lat + 0.004}"
        f"&profile=fastest&network={name}&user_id=anyone"
    )
    return client.get(f"/v1/routes?{query}", headers={"Authorization": f"Bearer {key}"})


def test_start_up_warms_in_the_background_while_healthz_answers_and_readyz_reports(cities, monkeypatch):
    loads: dict[int, int] = {}
    original = Registry._load_network

    def slow_load(self, row):  # a network that takes a while, as a large city does
        time.sleep(1.0)
        loads[row.id] = loads.get(row.id, 0) + 1
        return original(self, row)

    monkeypatch.setattr(Registry, "_load_network", slow_load)
    _, _, key, centres = cities
    with TestClient(create_app(_settings(cities, request_threads=1, network_load_wait_s=5.0))) as client:
        # The one request thread waits on the last network, not loaded for seconds yet …
        blocked = threading.Thread(target=lambda: _route(client, key, centres[-1], f"city-{CITIES - 1}"))
        blocked.start()
        time.sleep(0.1)
        # … while /healthz answers from the event loop at once.
        for _ in range(10):
            started = time.perf_counter()
            assert client.get("/healthz").status_code == 200
            assert time.perf_counter() - started < 0.3
            time.sleep(0.05)
        assert blocked.is_alive(), "the request thread was busy all the while"
        blocked.join(30)
        # /readyz says what is going on, loading nothing itself.
        ready = client.get("/readyz")
        assert ready.status_code == 503
        checks = ready.json()["checks"]
        assert checks["networks"] == f"{CITIES} registered"
        assert "of 12 networks" in checks["warm_up"] and checks["loading"]
        # A network still loading after the request's wait: a 503 that says so, with Retry-After.
        pending = _route(client, key, centres[-1], f"city-{CITIES - 1}")
        if pending.status_code == 503:
            assert pending.json()["code"] == "NetworkLoading" and pending.headers["Retry-After"]
        deadline = time.monotonic() + 60
        while client.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline, client.get("/readyz").json()
            time.sleep(0.1)
        checks = client.get("/readyz").json()["checks"]
        assert len(checks["loaded"]) == CITIES and "loading" not in checks
        for i, centre in enumerate(centres):
            answer = _route(client, key, centre, f"city-{i}")
            assert answer.status_code == 200, answer.json()["detail"]
        assert sorted(loads.values()) == [1] * CITIES, "each network loaded once"
        metrics = client.get("/metrics").text
        assert 'procab_warmup_networks{state="done"} 12.0' in metrics
        assert 'procab_networks{state="loaded"} 12.0' in metrics


def test_networks_are_listed_without_loading_them(cities):
    _, _, key, _ = cities
    with TestClient(create_app(_settings(cities, preload_networks=False))) as client:
        listed = client.get("/v1/networks", headers={"Authorization": f"Bearer {key}"}).json()["networks"]
        assert [n["name"] for n in listed] == sorted(f"city-{i}" for i in range(CITIES))
        assert client.app.state.procab.predictor.registry.networks.status().loaded == ()
        served = client.app.state.procab.predictor.registry.network
        with client.app.state.procab.factory() as db:
            from app.db import queries

            row = queries.get_network(db, name="city-3")
            shown = next(n for n in listed if n["name"] == "city-3")
            assert tuple(shown["bbox"]) == pytest.approx(served(row).bbox, abs=1e-6)


def test_a_network_that_does_not_fit_beside_those_in_use_is_refused_not_reloaded(cities, monkeypatch):
    loads: dict[int, int] = {}
    original = Registry._load_network

    def counted(self, row):
        loads[row.id] = loads.get(row.id, 0) + 1
        return original(self, row)

    monkeypatch.setattr(Registry, "_load_network", counted)
    _, _, key, centres = cities
    # Room for about four of the twelve.
    probe = TestClient(create_app(_settings(cities, preload_networks=False)))
    with probe as client:
        first = _route(client, key, centres[0], "city-0")
        assert first.status_code == 200, first.json()
        one = client.app.state.procab.predictor.registry.networks.status().nbytes
    loads.clear()
    with TestClient(create_app(_settings(cities, networks_cache_mb=4.5 * one / 2**20))) as client:
        deadline = time.monotonic() + 60
        while not client.app.state.procab.warmup.status.finished:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        ready = client.get("/readyz")
        assert ready.status_code == 200, ready.json()  # what fits is warm; the rest load on first use
        checks = ready.json()["checks"]
        assert len(checks["loaded"]) == 4 and len(checks["skipped"]) == CITIES - 4
        assert all("PROCAB_NETWORKS_CACHE_MB" in why for why in checks["skipped"].values())
        loaded = set(checks["loaded"])
        skipped = sorted(set(checks["skipped"]))
        before = dict(loads)
        # Alternating between networks in use and others: the others are refused each time, nothing is evicted
        # and nothing reloaded (the networks in use were used within the minute).
        for _ in range(5):
            for name in sorted(loaded):
                assert _route(client, key, centres[int(name.split("-")[1])], name).status_code == 200
            refused = _route(client, key, centres[int(skipped[0].split("-")[1])], skipped[0])
            assert refused.status_code == 503
            body = refused.json()
            assert body["code"] == "NetworkCapacity" and "PROCAB_NETWORKS_CACHE_MB" in body["detail"]
            assert refused.headers["Retry-After"]
        assert loads == before
        assert set(client.get("/readyz").json()["checks"]["loaded"]) == loaded


def test_sigterm_stops_the_server_within_its_deadline_while_it_warms_up(cities):
    import os
    import signal
    import socket
    import subprocess
    import sys
    import urllib.request

    data_dir, url, _, _ = cities
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "PROCAB_SHUTDOWN_TIMEOUT_S": "2"}
    server = subprocess.Popen(
        [sys.executable, "-c", "from app.cli import main; main()", "--data-dir", str(data_dir), "--database", url,
         "serve", "--port", str(port)],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1):
                    break
            except OSError:
                assert server.poll() is None and time.monotonic() < deadline, server.stderr.read()
                time.sleep(0.05)
        server.send_signal(signal.SIGTERM)  # the warm-up is loading networks in the background
        started = time.monotonic()
        assert server.wait(timeout=10) in (0, -signal.SIGTERM)  # uvicorn re-raises the signal once it is done
        assert time.monotonic() - started < 10
        said = server.stderr.read() if server.stderr else ""
        assert "warming up 12 network(s)" in said and "stopping: background work is dropped" in said, said
    finally:
        if server.poll() is None:
            server.kill()
