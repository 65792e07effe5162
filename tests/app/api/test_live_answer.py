"""A live update whose car has stayed on its segment reuses the last posterior's places, guess and
route sums (``LiveAnswer``) and answers exactly as a server that computes everything afresh."""

from __future__ import annotations

from app.db.tables import Network
from app.services.predictor import CacheLimits, LiveUpdate, Observers, Predictor


def _answer(update: LiveUpdate) -> dict:
    route = update.route
    return {
        "current": update.current_segment,
        "places": [(p.segment, round(p.probability, 12), p.lon, p.lat) for p in update.destinations],
        "guess": update.best_guess,
        "ending": update.ending_soon,
        "route": None if route is None else [int(s) for s in route.segments],
        "etas": {goal: (d.mean_s, d.interval_s) for goal, d in update.etas.items()},
    }


def test_a_car_on_the_same_segment_is_answered_from_the_last_posterior_as_afresh(world):
    points = world.timed_points(world.fresh_trips[2])
    half = points[: len(points) // 2]
    lon, lat, t = half[-1]
    stopped = [*half, *([lon, lat, t + 15.0 * i] for i in range(1, 6))]  # waiting at a light: five more points
    trace = [(seq, p[0], p[1], p[2]) for seq, p in enumerate(stopped)]
    solves: list[str] = []
    kept = Predictor(world.data_dir, observers=Observers(solve=lambda kind, seconds: solves.append(kind)))
    with world.factory() as session:
        network = session.get(Network, world.network_id)
        resolved = kept.registry.resolve(session, network, world.user)
        answers = []
        for n in range(1, len(trace) + 1):
            before = len(solves)
            answers.append(_answer(kept.live.update(session, resolved, world.user, "trip", trace[:n], 3)))
            if n > len(half):  # same segment as the point before: no new posterior, no new search
                assert answers[-1]["current"] == answers[-2]["current"]
                assert "destination" not in solves[before:] and "eta" not in solves[before:], solves[before:]
        assert answers[-1]["places"] and answers[-1]["etas"]
        # Each answer as a predictor that never saw the trip gives it (its cache holds nothing to reuse).
        for n in (len(half), len(half) + 1, len(trace)):
            afresh = Predictor(world.data_dir)
            fresh_resolved = afresh.registry.resolve(session, network, world.user)
            assert (
                _answer(afresh.live.update(session, fresh_resolved, world.user, "trip", trace[:n], 3)) == answers[n - 1]
            )
        # Another k is another answer: computed, not reused.
        before = len(solves)
        more = _answer(kept.live.update(session, resolved, world.user, "trip", trace, 5))
        assert "destination" in solves[before:] and len(more["places"]) >= len(answers[-1]["places"])


def test_live_trips_are_held_within_their_memory_cap_and_rebuilt_when_dropped(world):
    """The live-trip cache weighs each trip by its tracker's vectors (four over the segments) and drops the
    least recently updated beyond ``live_memory_mb``; a dropped trip is rebuilt from its points, alike."""
    trips = {}
    for name, segments in (("a", world.fresh_trips[0]), ("b", world.fresh_trips[1])):
        points = world.timed_points(segments)
        trips[name] = [(seq, p[0], p[1], p[2]) for seq, p in enumerate(points[: len(points) // 2])]
    m = world.network.n_segments
    roomy, tight = Predictor(world.data_dir), Predictor(world.data_dir, CacheLimits(live_memory_mb=(5 * m * 8) / 2**20))
    with world.factory() as session:
        network = session.get(Network, world.network_id)
        answers = {}
        for predictor in (roomy, tight):
            resolved = predictor.registry.resolve(session, network, world.user)
            for name, points in trips.items():
                answers[predictor, name] = _answer(
                    predictor.live.update(session, resolved, world.user, name, points, 3)
                )
        entries, held = roomy.cache_sizes()["live_trip"]
        assert entries == 2 and held == 2 * 4 * m * 8  # prior, Z(o→·), the posterior and the next turns' sums
        entries, held = tight.cache_sizes()["live_trip"]
        assert entries == 1 and held == 4 * m * 8  # room for one: trip a was dropped
        assert answers[tight, "a"] == answers[roomy, "a"] and answers[tight, "b"] == answers[roomy, "b"]
        resolved = tight.registry.resolve(session, network, world.user)
        more = trips["a"] + [(len(trips["a"]), *world.timed_points(world.fresh_trips[0])[len(trips["a"])])]
        again = _answer(tight.live.update(session, resolved, world.user, "a", more, 3))
        fresh = Predictor(world.data_dir)
        assert again == _answer(
            fresh.live.update(session, fresh.registry.resolve(session, network, world.user), world.user, "a", more, 3)
        )


def test_a_live_trip_idle_past_its_time_leaves_the_cache_and_is_rebuilt_alike(world, monkeypatch):
    """A trip not updated in this process for ``idle_s`` (ended in another process, or gone quiet) is swept out
    at a later update of any trip; when it sends again it is rebuilt from its points, with the same answer."""
    import app.services.live_trips as live_trips

    clock = [1000.0]
    monkeypatch.setattr(live_trips.time, "monotonic", lambda: clock[0])
    trips = {}
    for name, segments in (("a", world.fresh_trips[0]), ("b", world.fresh_trips[1])):
        points = world.timed_points(segments)
        trips[name] = [(seq, p[0], p[1], p[2]) for seq, p in enumerate(points[: len(points) // 2])]
    predictor = Predictor(world.data_dir)
    with world.factory() as session:
        network = session.get(Network, world.network_id)
        resolved = predictor.registry.resolve(session, network, world.user)
        first = _answer(predictor.live.update(session, resolved, world.user, "a", trips["a"], 3))
        clock[0] += live_trips.IDLE_S / 2
        predictor.live.update(session, resolved, world.user, "b", trips["b"], 3)
        assert predictor.cache_sizes()["live_trip"][0] == 2  # a is idle for half the time: kept
        clock[0] += live_trips.IDLE_S / 2 + 1
        predictor.live.update(session, resolved, world.user, "b", trips["b"], 3)
        assert predictor.cache_sizes()["live_trip"][0] == 1, "a, idle past its time, was swept"
        again = _answer(predictor.live.update(session, resolved, world.user, "a", trips["a"], 3))
        assert again == first
        assert predictor.cache_sizes()["live_trip"][0] == 2
