"""The served best guess follows the trip's progress: training stores how far it is pulled toward the car
(``EndingSoon``, chosen on held-out trips), and predictions and live trips move the posterior's median toward
the car by the chance that the trip ends within the stretch, and say that chance; they also say where the car
turns next (the next turn marginal over the destination posterior)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from app.db import queries
from app.db.tables import Network
from app.services.predictor import Predictor
from models.matching.trace import Trace
from models.maxent.progress import DRIVEN_GRID_M, STRETCH_CANDIDATES_M, EndingSoon


def _table(value: float) -> tuple[float, ...]:
    return tuple(np.full(DRIVEN_GRID_M.shape[0], value))


def test_training_stores_the_pull_and_predictions_apply_it(world):
    points = np.asarray(world.timed_points(world.fresh_trips[2]), dtype=np.float64)
    trace = Trace("request", points[: len(points) * 2 // 3], world.user)
    predictor = Predictor(world.data_dir)
    with world.factory() as session:
        network = session.get(Network, world.network_id)
        resolved = predictor.registry.resolve(session, network, world.user)
        stored = queries.destination_ending(session, network_id=world.network_id)
        assert stored is not None and resolved.ending == stored
        assert stored.stretch_m in STRETCH_CANDIDATES_M
        found, matched = predictor.destinations.predict(session, resolved, world.user, trace, 3)
        driven = float(world.network.length_m[matched.segments].sum())
        assert found.ending_soon is not None and found.ending_soon.within_m == stored.stretch_m
        assert found.ending_soon.probability == pytest.approx(float(stored.probability(driven)), abs=1e-4)
        # The pull, exactly: none, all the way to the car, half way.
        index = resolved.network.segments
        car = index.xy[int(matched.segments[-1])]

        def guess_xy(value: float | None) -> np.ndarray:
            ending = None if value is None else EndingSoon(1000.0, _table(value))
            answer, _ = predictor.destinations.predict(
                session, dataclasses.replace(resolved, ending=ending), world.user, trace, 3
            )
            return index.to_xy(np.array([answer.best_guess]))[0]

        median = guess_xy(None)
        assert np.hypot(*(guess_xy(0.0) - median)) < 0.5  # metres (lon/lat rounded to 6 decimals)
        assert np.hypot(*(guess_xy(1.0) - car)) < 0.5
        assert np.hypot(*(guess_xy(0.5) - (car + median) / 2)) < 0.5
        assert np.hypot(*(median - car)) > 50.0  # the pull is visible on this trip
        # The next turn: the ways on from the car's segment, marginal over the posterior, with the trip ending here.
        turns = found.next_turns
        assert turns is not None
        current = int(matched.segments[-1])
        network = world.network
        ways = network.turn_targets[network.turn_offsets[current] : network.turn_offsets[current + 1]]
        assert sorted(t.segment for t in turns.turns) == sorted(int(w) for w in ways)
        chances = [t.probability for t in turns.turns]
        assert chances == sorted(chances, reverse=True)
        assert sum(chances) + turns.ends_here == pytest.approx(1.0, abs=1e-3)
        tracker = predictor.destinations.tracker(session, resolved, world.user, int(matched.segments[0]))
        start, end = network.turn_offsets[current], network.turn_offsets[current + 1]
        direct, stop = tracker.next_turns(
            current, ways.astype(np.int64), -resolved.weights.planner.turn_cost[start:end]
        )
        assert {t.segment: t.probability for t in turns.turns} == pytest.approx(
            dict(zip(map(int, ways), direct, strict=True)), abs=1e-4
        )
        assert turns.ends_here == pytest.approx(stop, abs=1e-4)


def test_a_live_trip_says_how_likely_it_is_to_end_soon_and_where_it_turns_next(world, client):
    points = world.timed_points(world.fresh_trips[0])
    trip_id = world.start_trip(client, world.client_key)
    chances = []
    for response in world.post_each_point(client, trip_id, points, world.client_key):
        body = response.json()
        if body["destinations"]:
            assert set(body["ending_soon"]) == {"within_m", "probability"}
            chances.append(body["ending_soon"]["probability"])
            turns = body["next_turns"]
            assert turns["turns"] and 0.0 <= turns["ends_here"] <= 1.0
            assert sum(t["probability"] for t in turns["turns"]) + turns["ends_here"] == pytest.approx(1.0, abs=1e-3)
    assert chances and all(0.0 <= c <= 1.0 for c in chances)
    assert chances[-1] > chances[0]  # the further the trip has come, the likelier it ends soon
