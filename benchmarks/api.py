"""Load on the running API over Porto: live trips streaming real GPS, plus route and predict requests.

Sets up its own world in a temporary directory (the Porto network; population and per-taxi weights from
the planted generator, activated as a training would — this measures serving, not training), starts
``procab serve --workers 2``, and drives it from this process (asyncio on uvloop, ``benchmarks.wire``'s lean
keep-alive client: httpx's cost ~1 ms of CPU per request, taken from the server on these shared cores):
1. steady load — 32 live trips each posting one point per second (real Porto taxi traces, 15 s apart
   in the data, replayed at 1 s), 4 routes/s and 2 predictions/s; p50/p99 per endpoint, the median of
   ``--repeats`` runs (the machine is shared: single runs vary by 2× and more);
2. the server's own account of a point update, from every worker's ``/metrics``: time in the handler and
   per stage (auth, each SQL statement, matching, the destination posterior, ETAs, the remaining route);
3. a ramp — ever more live trips — to the rates at which the point updates' p99 passes 25 ms and 100 ms;
4. two servers — two ``procab serve`` processes on two ports over one database, every car alternating
   between them — errors, and whether each trip's last answer is the one a single server gives.
Baseline in the same run: GET /healthz (the HTTP floor) and the predictor's live update called in-process.
The load generator shares the machine's 2 cores with the server: the figures include that contention.
4xx answers are counted apart from errors (a route between trace ends outside the extract is a 400).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Awaitable
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from benchmarks.common import REPO, report, shared_data
from benchmarks.servers import NotReady, free_port, wait_until_ok
from benchmarks.wire import Answer, Connection, WireError


def build(data_dir: Path, url: str, traces: list) -> tuple[str, str, list[str]]:
    """Network, weights and keys; returns (admin key, client key, the users with weights)."""
    from app.auth import new_key
    from app.catalog import register_current_network
    from app.db import queries
    from app.db.engine import make_engine, session_factory, transaction
    from app.db.migrate import upgrade
    from app.io.artifacts import save_network
    from app.io.osm import read_osm
    from models.evaluation.drivers import planted_drivers
    from models.maxent.graph import TurnGraph
    from models.maxent.margin import spectral_radius_bound
    from models.network.features import FEATURE_SET_VERSION, turn_features

    osm = shared_data("porto/porto.osm.pbf")
    assert osm is not None
    network, _ = read_osm(osm)
    features = turn_features(network)
    save_network(data_dir, "porto", network, features=features)
    upgrade(url)
    factory = session_factory(make_engine(url))
    graph = TurnGraph(network, features)
    population, _, drivers = planted_drivers(graph, 2, 4, np.random.default_rng(3))
    users = sorted({t.user for t in traces})[:8]

    def certified(theta: np.ndarray) -> dict[str, float]:
        # What a training stores with a row (``app.jobs.training``): without it, every process would certify the
        # margin itself at a row's first request (~0.2 s on Porto), which no trained deployment does.
        return {"spectral_radius_bound": spectral_radius_bound(network, graph.rewards(theta), ordering=graph.ordering)}

    with transaction(factory) as session:
        row = register_current_network(session, data_dir, "porto")
        rows = [queries.NewWeights("population", "", population.tolist(), certified(population))]
        rows += [
            queries.NewWeights("user", user, d.theta.tolist(), certified(d.theta))
            for user, d in zip(users, drivers, strict=False)
        ]
        queries.store_and_activate(
            session,
            network=row,
            job_id=None,
            feature_names=graph.feature_names,
            feature_set_version=FEATURE_SET_VERSION,
            weights=rows,
        )
        admin, _ = new_key(session, role="admin")
        client, _ = new_key(session, role="client")
    return admin, client, users


class Recorder:
    """Latencies by request kind, of the requests sent from ``after`` on (the start's burst is warm-up)."""

    def __init__(self, after: float = 0.0) -> None:
        self.after = after
        self.latency: dict[str, list[float]] = defaultdict(list)
        self.errors: dict[str, int] = defaultdict(int)
        self.refused: dict[str, int] = defaultdict(int)
        self.answers: dict[str, Any] = {}  # a trip's (trace, user, seq, answer) at its last answer

    async def call(self, name: str, request: Awaitable[Answer]) -> Answer | None:
        started = time.perf_counter()
        try:
            response = await request
        except (WireError, OSError):
            self.errors[name] += 1
            return None
        if started >= self.after:
            self.latency[name].append(time.perf_counter() - started)
        if response.status_code >= 500:
            self.errors[name] += 1
        elif response.status_code >= 400:
            self.refused[name] += 1
        return response

    def percentiles(self, name: str) -> tuple[float, float]:
        values = np.asarray(self.latency[name]) * 1000
        return (float("nan"), float("nan")) if values.size == 0 else tuple(np.percentile(values, [50, 99]))  # type: ignore[return-value]


POINTS = "POST /v1/trips/{id}/points"
#: seconds of load before anything is recorded: every car starts its trip in its first START_S seconds, a
#: burst no fleet sends (at a few hundred cars, all in one second, its backlog outlasted the warm-up)
WARM_UP_S = 5.0
START_S = 4


def _offset(i: int) -> float:
    """Car i's low-discrepancy offset within a second, in [0, 1): at one point a second each, cars whose
    offsets match post in the same instant, every second."""
    return (i * 0.6180339887498949) % 1.0


def _phase(i: int) -> float:
    """Car i's start: second i mod START_S, and within it its offset (cars are not in step)."""
    return float(i % START_S) + _offset(i)


#: new trips a second during the recorded load (each another car, streaming until the end)
ARRIVALS_PER_S = 0.5
FIRST_POINT = "… a trip's first point (its prior and Z(o→·))"


async def live_trip(
    servers: list[tuple[str, int]],
    headers: dict[str, str],
    rec: Recorder,
    trace: Any,
    user: str,
    interval: float,
    phase: float,
    stop: float,
) -> None:
    """One car: a point every ``interval`` seconds, starting ``phase`` seconds in (cars are not in step), each
    point to the next of ``servers`` in turn (one kept-alive connection to each)."""
    connections = [Connection(host, port, headers) for host, port in servers]
    try:
        await asyncio.sleep(phase)
        created = await rec.call("POST /v1/trips", connections[0].request("POST", "/v1/trips", {"user_id": user}))
        if created is None or created.status_code != 201:
            return
        trip_id = created.json()["trip_id"]
        start = time.perf_counter()
        for seq, (lon, lat, t) in enumerate(trace.points):
            if time.perf_counter() >= stop:
                break
            body = {"points": [{"seq": seq, "lon": float(lon), "lat": float(lat), "t": float(t)}]}
            connection = connections[seq % len(connections)]
            name = POINTS if seq else FIRST_POINT
            answer = await rec.call(name, connection.request("POST", f"/v1/trips/{trip_id}/points", body))
            if answer is not None and answer.status_code == 200:
                rec.answers[trip_id] = (trace, user, seq, answer.body)
            await asyncio.sleep(max(0.0, start + (seq + 1) * interval - time.perf_counter()))
    finally:
        for connection in connections:
            await connection.close()


async def routes_and_predictions(
    server: tuple[str, int],
    headers: dict[str, str],
    rec: Recorder,
    traces: list[Any],
    users: list[str],
    stop: float,
    rate_routes: float,
    rate_predict: float,
) -> None:
    rng = np.random.default_rng(0)

    async def routes() -> None:
        connection = Connection(*server, headers)
        while time.perf_counter() < stop:
            trace = traces[int(rng.integers(len(traces)))]
            (lon0, lat0), (lon1, lat1) = trace.points[0, :2], trace.points[-1, :2]
            query = f"origin={lon0},{lat0}&destination={lon1},{lat1}&user_id={users[0]}"
            await rec.call("GET /v1/routes", connection.request("GET", f"/v1/routes?{query}"))
            await asyncio.sleep(1.0 / rate_routes)
        await connection.close()

    async def predictions() -> None:
        connection = Connection(*server, headers)
        while time.perf_counter() < stop:
            trace = traces[int(rng.integers(len(traces)))]
            half = trace.points[: max(2, trace.n_points // 2)].tolist()
            body = {"user_id": users[1], "points": half, "k": 5}
            await rec.call(
                "POST /v1/destinations/predict", connection.request("POST", "/v1/destinations/predict", body)
            )
            await asyncio.sleep(1.0 / rate_predict)
        await connection.close()

    await asyncio.gather(routes(), predictions())


async def run_load(
    servers: list[tuple[str, int]],
    key: str,
    traces: list[Any],
    users: list[str],
    trips: int,
    seconds: float,
    with_others: bool,
) -> Recorder:
    """``trips`` cars at 1 point/s (each alternating between ``servers``), with routes and predictions at
    4/s and 2/s if asked, and /healthz at 4/s, for ``seconds`` after a warm-up of ``WARM_UP_S`` (the cars
    start their trips in its first ``START_S`` seconds: not recorded); from then on a new trip starts every
    ``1 / ARRIVALS_PER_S`` s (another car), whose first point is recorded apart."""
    rec = Recorder(after=time.perf_counter() + WARM_UP_S)
    headers = {"authorization": f"Bearer {key}"}
    stop = time.perf_counter() + WARM_UP_S + seconds
    tasks = [
        live_trip(servers, headers, rec, traces[i % len(traces)], users[i % len(users)], 1.0, _phase(i), stop)
        for i in range(trips)
    ]
    arrivals = int(seconds * ARRIVALS_PER_S)
    tasks += [
        live_trip(servers, headers, rec, traces[(trips + i) % len(traces)], users[i % len(users)], 1.0,
                  WARM_UP_S + i / ARRIVALS_PER_S + _offset(trips + i), stop)
        for i in range(arrivals)
    ]  # fmt: skip
    if with_others:
        tasks.append(routes_and_predictions(servers[0], headers, rec, traces, users, stop, 4.0, 2.0))

    async def floor() -> None:
        connection = Connection(*servers[0])
        while time.perf_counter() < stop:
            await rec.call("GET /healthz", connection.request("GET", "/healthz"))
            await asyncio.sleep(0.25)
        await connection.close()

    tasks.append(floor())
    await asyncio.gather(*tasks)
    return rec


def scrape(base: str, scrapes: int = 24) -> dict[str, str]:
    """Every worker's /metrics text (by pid), from repeated scrapes: the kernel spreads connections over the
    workers, so a few dozen reach each."""
    out: dict[str, str] = {}
    for _ in range(scrapes):
        try:
            text = httpx.get(f"{base}/metrics", timeout=10).text
        except httpx.HTTPError:
            continue
        pid = next((line.split('"')[1] for line in text.splitlines() if line.startswith("procab_process{")), "?")
        out[pid] = text
    return out


def _totals(texts: dict[str, str], metric: str, label: str) -> dict[str, tuple[float, float]]:
    """(sum, count) of a histogram by one label's value, summed over the workers' expositions."""
    found: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0])
    for text in texts.values():
        for line in text.splitlines():
            for part, slot in (("_sum{", 0), ("_count{", 1)):
                if line.startswith(metric + part):
                    labels, value = line[len(metric + part) :].rsplit("} ", 1)
                    key = dict(item.split("=", 1) for item in labels.split(","))
                    if label in key:
                        found[key[label].strip('"')][slot] += float(value)
    return {k: (v[0], v[1]) for k, v in found.items()}


def server_stages(before: dict[str, str], after: dict[str, str]) -> list[tuple[str, str]]:
    """Mean server-side milliseconds per point update, by stage, between two scrapes."""
    rows = []

    def delta(metric: str, label: str) -> dict[str, tuple[float, float]]:
        a, b = _totals(before, metric, label), _totals(after, metric, label)
        return {k: (b[k][0] - a.get(k, (0.0, 0.0))[0], b[k][1] - a.get(k, (0.0, 0.0))[1]) for k in b}

    requests = delta("procab_request_seconds", "route")
    points = requests.get("/v1/trips/{trip_id}/points", (0.0, 0.0))
    updates = max(points[1], 1.0)
    every = sum(count for _, count in requests.values()) or 1.0
    rows.append(("server: point update, request to response", f"{points[0] / updates * 1000:.2f} ms mean"))
    stages = delta("procab_stage_seconds", "stage")
    solves = delta("procab_solve_seconds", "kind")
    for name, (total, count) in sorted(stages.items()):
        rows.append((f"server: {name}", f"{total / every * 1000:.2f} ms per request ({count / every:.1f} per request)"))
    for generation, (total, count) in sorted(delta("procab_gc_seconds", "generation").items()):
        mean = total / count * 1000 if count else 0.0
        rows.append((f"server: GC pauses, generation {generation}", f"{count:.0f} of {mean:.2f} ms mean"))
    for name in ("match", "destination", "eta", "route"):
        total, count = solves.get(name, (0.0, 0.0))
        rows.append((f"server: {name} (live updates and the rest)", f"{total / updates * 1000:.2f} ms per update"))
    return rows


def in_process_update(data_dir: Path, url: str, traces, user: str) -> float:  # type: ignore[no-untyped-def]
    """Median seconds of one live-trip update called directly on the predictor (no HTTP, no DB write)."""
    from app.db.engine import make_engine, session_factory
    from app.services.predictor import Predictor

    factory = session_factory(make_engine(url))
    predictor = Predictor(data_dir)
    times = []
    with factory() as session:
        resolved = predictor.registry.resolve(session, "porto", user)
        for k, trace in enumerate(traces[:8]):
            points = [(i, float(x), float(y), float(t)) for i, (x, y, t) in enumerate(trace.points)]
            for n in range(2, len(points) + 1):
                started = time.perf_counter()
                predictor.live.update(session, resolved, user, f"bench-{k}", points[:n], 5)
                times.append(time.perf_counter() - started)
    return float(np.median(times))


def start_server(data_dir: Path, url: str, workers: int) -> tuple[subprocess.Popen[bytes], int]:
    """``procab serve`` on a free port, once it answers /readyz. One API key serves every car here, so the
    per-key rate limit is lifted (a deployment gives each car its own key)."""
    port = free_port()
    env = {
        **os.environ,
        "PROCAB_EMBEDDED_WORKER": "false",
        "PROCAB_RATE_LIMIT_PER_S": "1000000",
        "PROCAB_RATE_LIMIT_BURST": "1000000",
    }
    server = subprocess.Popen(
        [sys.executable, "-c", "from app.cli import main; main()", "--data-dir", str(data_dir), "--database", url,
         "serve", "--port", str(port), "--workers", str(workers)],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        wait_until_ok(f"http://127.0.0.1:{port}/readyz", server, 120, poll_s=0.5)
    except NotReady as exc:
        stop_server(server)
        raise SystemExit(f"the server did not come up: {exc}") from None
    return server, port


def stop_server(server: subprocess.Popen[bytes]) -> None:
    os.killpg(server.pid, signal.SIGTERM)
    try:
        server.wait(timeout=20)
    except subprocess.TimeoutExpired:
        os.killpg(server.pid, signal.SIGKILL)


def _run(coroutine: Awaitable[Recorder]) -> Recorder:
    """The load generator on uvloop (the server's loop too): less of the shared cores spent on the client."""
    try:
        import uvloop
    except ImportError:  # pragma: no cover - uvicorn[standard] brings it
        return asyncio.run(coroutine)  # type: ignore[arg-type]
    return uvloop.run(coroutine)  # type: ignore[arg-type]


def _comparable(body: bytes) -> dict[str, Any]:
    """What a trip's answer says about the trip (not its id, nor which weights row served it)."""
    answer = json.loads(body)
    return {key: answer[key] for key in ("points", "matched", "destinations", "best_guess", "route")}


async def replay(server: tuple[str, int], key: str, trips: list[tuple[Any, str, int]]) -> list[bytes]:
    """Each (trace, user, last seq) trip's points up to that seq, one request each, to a fresh trip on one
    server; its last answers."""
    connection = Connection(*server, {"authorization": f"Bearer {key}"})
    out = []
    for trace, user, seq_end in trips:
        created = await connection.request("POST", "/v1/trips", {"user_id": user})
        trip_id = created.json()["trip_id"]
        answer = None
        for seq, (lon, lat, t) in enumerate(trace.points[: seq_end + 1]):
            body = {"points": [{"seq": seq, "lon": float(lon), "lat": float(lat), "t": float(t)}]}
            answer = await connection.request("POST", f"/v1/trips/{trip_id}/points", body)
        assert answer is not None
        out.append(answer.body)
    await connection.close()
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=40.0, help="length of the steady-load phase")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--database", default=None, help="database URL (default: SQLite in the temp directory)")
    parser.add_argument("--repeats", type=int, default=3, help="steady-load runs (medians reported)")
    parser.add_argument("--ramp-seconds", type=float, default=15.0, help="length of each step of the ramp")
    parser.add_argument("--ramp-repeats", type=int, default=1, help="runs of each step of the ramp (medians)")
    args = parser.parse_args(argv)
    trips_file = shared_data("porto/trips_2013-07-01.csv")
    if trips_file is None or shared_data("porto/porto.osm.pbf") is None:
        print("\n## API load: skipped (Porto shared data not present)")
        return
    from app.io.traces import read_traces

    traces = [t for t in read_traces(trips_file, "porto").traces if t.n_points >= 40]
    with tempfile.TemporaryDirectory() as directory:
        data_dir = Path(directory)
        url = args.database or f"sqlite:///{data_dir / 'procab.db'}"
        _, client, users = build(data_dir, url, traces)
        floor_update = in_process_update(data_dir, url, traces, users[0])
        server, port = start_server(data_dir, url, args.workers)
        one = [("127.0.0.1", port)]
        base = f"http://127.0.0.1:{port}"
        try:
            _run(run_load(one, client, traces, users, 8, 8.0, True))  # warm every worker's caches
            names = [POINTS, FIRST_POINT, "GET /v1/routes", "POST /v1/destinations/predict", "GET /healthz"]
            runs, stage_rows = [], []
            for repeat in range(max(args.repeats, 1)):
                before = scrape(base)
                runs.append(_run(run_load(one, client, traces, users, 32, args.seconds, True)))
                if repeat == 0:
                    stage_rows = server_stages(before, scrape(base))
            rows = []
            for name in names:
                p50s, p99s = zip(*(run.percentiles(name) for run in runs), strict=True)
                count = sum(len(run.latency[name]) for run in runs)
                errors = sum(run.errors[name] for run in runs)
                refused = sum(run.refused[name] for run in runs)
                rows.append(
                    (
                        name,
                        f"p50 {np.median(p50s):6.1f} ms · p99 {np.median(p99s):6.1f} ms (medians of {len(runs)} runs; "
                        f"p99 {min(p99s):.1f}–{max(p99s):.1f}) · {count:,} requests, {errors} errors, "
                        f"{refused} refused (4xx)",
                    )
                )
            update_p50 = float(np.median([run.percentiles(names[0])[0] for run in runs])) / 1000
            rows.append(
                (
                    "baseline: live update in-process",
                    f"{floor_update * 1000:.2f} ms (HTTP p50 is {update_p50 / floor_update:.1f}x)",
                )
            )
            report(
                f"API load on Porto: 32 live trips at 1 point/s + 4 routes/s + 2 predictions/s, {args.workers} workers",
                rows + stage_rows,
            )
            ramp_rows = []
            crossed: dict[float, float] = {}
            for trips in (16, 32, 64, 96, 128, 192, 256, 320, 384, 448, 512):
                rates, step_p99s, failed = [], [], 0
                for _ in range(max(args.ramp_repeats, 1)):
                    rec = _run(run_load(one, client, traces, users, trips, args.ramp_seconds, False))
                    values = np.asarray(rec.latency[POINTS] + rec.latency[FIRST_POINT])
                    rates.append(values.size / args.ramp_seconds)
                    step_p99s.append(float(np.percentile(values, 99)) * 1000 if values.size else float("inf"))
                    failed += sum(rec.errors[n] + rec.refused[n] for n in (POINTS, FIRST_POINT))
                rate, p99 = float(np.median(rates)), float(np.median(step_p99s))
                spread = (
                    f" (median of {len(step_p99s)}: {min(step_p99s):.1f}–{max(step_p99s):.1f})"
                    if len(step_p99s) > 1
                    else ""
                )
                ramp_rows.append(
                    (f"{trips} live trips", f"{rate:6.0f} updates/s · p99 {p99:7.1f} ms{spread} · {failed} failed")
                )
                for limit in (25.0, 100.0):
                    if p99 > limit and limit not in crossed:
                        crossed[limit] = rate
                if p99 > 100.0:
                    break
            for limit in (25.0, 100.0):
                where = f"about {crossed[limit]:.0f} point updates/s" if limit in crossed else "not within the ramp"
                ramp_rows.append((f"p99 passes {limit:.0f} ms at", where))
            report(f"API ramp: live trips at 1 point/s each, {args.workers} workers", ramp_rows)
        finally:
            stop_server(server)
        two_servers(data_dir, url, client, traces, users, args.seconds)


def two_servers(data_dir: Path, url: str, key: str, traces: list[Any], users: list[str], seconds: float) -> None:
    """Two ``procab serve`` processes (one worker each) on two ports over one database; every car sends its
    points to them in turn. Then each trip's points, up to the last answered one, are replayed to a fresh
    trip on one server alone: the answers must be the same."""
    (a, port_a), (b, port_b) = start_server(data_dir, url, 1), start_server(data_dir, url, 1)
    servers = [("127.0.0.1", port_a), ("127.0.0.1", port_b)]
    try:
        _run(run_load(servers, key, traces, users, 8, 8.0, False))  # warm both
        rec = _run(run_load(servers, key, traces, users, 32, seconds, False))
        trips = list(rec.answers.values())
        alone = asyncio.run(replay(servers[0], key, [(trace, user, seq) for trace, user, seq, _ in trips]))
        pairs = [(_comparable(body), _comparable(other)) for (*_, body), other in zip(trips, alone, strict=True)]
        same = sum(x == y for x, y in pairs)
        differ = sorted({key for x, y in pairs for key in x if x[key] != y[key]})
        p50, p99 = rec.percentiles(POINTS)
        rows = [
            (POINTS, f"p50 {p50:6.1f} ms · p99 {p99:6.1f} ms · {len(rec.latency[POINTS]):,} requests"),
            (
                "errors / refused (4xx)",
                f"{rec.errors[POINTS] + rec.errors[FIRST_POINT]} / {rec.refused[POINTS] + rec.refused[FIRST_POINT]}",
            ),
            ("same final answer as one server alone", f"{same} of {len(trips)} trips"),
            ("… where they differ", ", ".join(differ) or "nowhere"),
        ]
        report("Two servers (1 worker each, one database), every car alternating between them", rows)
    finally:
        stop_server(a)
        stop_server(b)


if __name__ == "__main__":
    main()
