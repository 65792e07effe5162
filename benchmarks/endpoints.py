"""Routes asked for by coordinates against routes between the matched end segments, on held-out trips.

On a deployment trained with ``procab train`` (``--data-dir DIR``: the Porto network, the shared trips and a
training run, as for ``benchmarks.serving``), for every held-out trip (each user's latest share, as the
training job holds them out): the served route from the trip's first to its last GPS point, as
``GET /v1/routes`` chooses it (``Predictor.choose_endpoints``: every segment near each coordinate, priced by
the served weights), against the route between the trip's matched first and last segments (what the
training job's held-out metrics score). Both are scored by the share of the driven (matched) path's length
they cover (seed Table 2), for the personalised weights and for ``profile=fastest`` (the trivial baseline),
with the paired difference and its 95 % interval.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from benchmarks.common import report


def _interval(differences: np.ndarray) -> str:
    mean = float(differences.mean())
    half = 1.96 * float(differences.std(ddof=1)) / np.sqrt(differences.shape[0])
    return f"{100 * mean:+.1f} pp [{100 * (mean - half):+.1f}, {100 * (mean + half):+.1f}]"


def _heading(points: list[list[float]], end: int) -> float | None:
    """Degrees from north of the first move away from the trip's first point (end=1) or of the last move
    into its last point (end=−1), over GPS points at least 10 m apart; None when the car never moved."""
    from models.network.geo import haversine_m, initial_bearing_deg

    ordered = points if end == 1 else points[::-1]
    here = ordered[0]
    for there in ordered[1:]:
        if float(haversine_m(here[0], here[1], there[0], there[1])) >= 10.0:
            a, b = (here, there) if end == 1 else (there, here)
            return float(initial_bearing_deg(a[0], a[1], b[0], b[1])) % 360.0
    return None


def run(data_dir: Path, every_trip: bool = False) -> None:
    from sqlalchemy import select

    from app.db.engine import database_url, make_engine, session_factory
    from app.db.queries import training_trips
    from app.db.tables import Trip
    from app.jobs.training import TrainingParameters, split_by_time
    from app.services.predictor import NoSegmentError, Predictor
    from app.settings import Settings
    from models.evaluation.metrics import route_match, share_at_least
    from models.network.planning import NoRouteError

    settings = Settings(data_dir=data_dir)
    factory = session_factory(make_engine(database_url(settings)))
    predictor = Predictor(data_dir)
    keys = ("matched", "coordinates", "bearings", "fastest_matched", "fastest_coord")
    scores: dict[str, list[float]] = {k: [] for k in keys}
    wrong_origin = wrong_destination = skipped = 0
    with factory() as session:
        network = predictor.registry.network_row(session, None)
        trips = training_trips(session, network_id=network.id)
        held_out = trips if every_trip else split_by_time(trips, TrainingParameters()).held_out
        wanted = select(Trip.id, Trip.points, Trip.breaks).where(Trip.id.in_([t.trip_id for t in held_out]))
        points = {trip_id: trip_points for trip_id, trip_points, breaks in session.execute(wanted) if breaks == 0}
        pieces = len(held_out) - len(points)
        for trip in held_out:
            if trip.trip_id not in points:
                continue  # matched in pieces: its GPS ends are not its path's ends
            path = np.asarray(trip.segment_path, dtype=np.int64)
            first, last = points[trip.trip_id][0], points[trip.trip_id][-1]
            resolved = predictor.registry.resolve(session, network, trip.user)
            served = resolved.network
            try:
                origins = served.endpoints("origin", first[0], first[1])
                destinations = served.endpoints("destination", last[0], last[1])
                chosen = predictor.routing.choose_endpoints(resolved, origins, destinations, "personalized")
                fastest = predictor.routing.choose_endpoints(resolved, origins, destinations, "fastest")
                between = resolved.weights.planner.route(int(path[0]), int(path[-1]))
                # What a client with the trace knows too: the heading at each end (None while standing).
                heading_o, heading_d = _heading(points[trip.trip_id], 1), _heading(points[trip.trip_id], -1)
                headed_o = origins if heading_o is None else served.endpoints("origin", *first[:2], bearing=heading_o)
                headed_d = destinations if heading_d is None else served.endpoints("d", *last[:2], bearing=heading_d)
                headed = predictor.routing.choose_endpoints(resolved, headed_o, headed_d, "personalized")
                fastest_between = served.fastest.route(int(path[0]), int(path[-1]))
            except (NoSegmentError, NoRouteError):
                skipped += 1
                continue
            length = served.network.length_m
            scores["matched"].append(route_match(length, path, between.segments))
            scores["coordinates"].append(route_match(length, path, chosen.route.segments))
            scores["bearings"].append(route_match(length, path, headed.route.segments))
            scores["fastest_matched"].append(route_match(length, path, fastest_between.segments))
            scores["fastest_coord"].append(route_match(length, path, fastest.route.segments))
            wrong_origin += int(chosen.origin.segment != path[0])
            wrong_destination += int(chosen.destination.segment != path[-1])
    arrays = {k: np.asarray(v) for k, v in scores.items()}
    n = arrays["matched"].shape[0]

    def row(key: str) -> str:
        return f"{100 * arrays[key].mean():.1f} %  (≥ 90 %: {100 * share_at_least(arrays[key]):.1f} %)"

    report(
        f"Routes from coordinates on {n} {'stored' if every_trip else 'held-out'} Porto trips in one piece "
        f"({pieces} matched in pieces left out; {skipped} skipped: an end off the map or no route)",
        [
            ("personalised, matched end segments", row("matched")),
            ("personalised, from the GPS coordinates", row("coordinates")),
            ("  coordinates − matched (paired, 95 %)", _interval(arrays["coordinates"] - arrays["matched"])),
            ("personalised, coordinates and end bearings", row("bearings")),
            ("  with bearings − matched (paired, 95 %)", _interval(arrays["bearings"] - arrays["matched"])),
            ("baseline: fastest, matched end segments", row("fastest_matched")),
            ("baseline: fastest, from the coordinates", row("fastest_coord")),
            ("personalised − fastest, from coordinates", _interval(arrays["coordinates"] - arrays["fastest_coord"])),
            (
                "chosen end ≠ matched end segment",
                f"origin {100 * wrong_origin / max(n, 1):.0f} %, "
                f"destination {100 * wrong_destination / max(n, 1):.0f} %",
            ),
        ],
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data-dir", type=Path, required=True, help="a deployment with trained Porto weights")
    parser.add_argument(
        "--every-trip", action="store_true", help="every stored trip, trained on or not (more trips, same question)"
    )
    args = parser.parse_args(argv)
    run(args.data_dir, args.every_trip)


if __name__ == "__main__":
    main()
