import numpy as np
import pytest

from models.evaluation.drivers import path_polyline, render_gps, sample_od_pairs
from models.evaluation.metrics import route_match
from models.matching.hmm import MapMatcher, MatcherConfig, SegmentGeometryIndex
from models.matching.trace import Trace
from models.network.features import travel_time_s
from models.network.geo import EARTH_RADIUS_M, haversine_m
from models.network.planning import RoutePlanner
from models.network.synthetic import synthetic_city
from tests.conftest import require_shared


def planned_traces(network, n, rng, *, interval_s=15.0, sigma_m=10.0):
    planner = RoutePlanner(network, travel_time_s(network)[network.turn_targets])
    out = []
    for origin, goal in sample_od_pairs(network, n, rng, min_distance_m=1500.0):
        path = planner.route(int(origin), int(goal)).segments
        out.append((path, render_gps(network, path, rng, sigma_m=sigma_m, interval_s=interval_s)))
    return out


def displace(points, share, rng, low=150.0, high=400.0):
    out = points.copy()
    hit = rng.random(points.shape[0]) < share
    hit[[0, -1]] = False
    angle = rng.uniform(0, 2 * np.pi, hit.sum())
    distance = rng.uniform(low, high, hit.sum())
    lat0 = np.radians(points[0, 1])
    out[hit, 1] += np.degrees(distance * np.sin(angle) / EARTH_RADIUS_M)
    out[hit, 0] += np.degrees(distance * np.cos(angle) / (EARTH_RADIUS_M * np.cos(lat0)))
    return out, int(hit.sum())


@pytest.fixture(scope="module")
def city():
    network, _ = synthetic_city(4000, np.random.default_rng(70))
    return network, MapMatcher(network)


def distance_to_polyline(index, points_lonlat, line_lonlat):
    p = index.to_xy(points_lonlat)
    a = index.to_xy(line_lonlat[:-1])
    b = index.to_xy(line_lonlat[1:])
    ab = b - a
    t = np.clip(np.einsum("pkd,kd->pk", p[:, None, :] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
    nearest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(nearest - p[:, None, :], axis=2).min(axis=1)


def test_candidates_are_projections_onto_nearby_segments(city):
    network, _ = city
    index = SegmentGeometryIndex(network)
    segment = 123
    geometry = network.geometry(segment)
    midpoint_xy = index.to_xy(geometry).mean(axis=0)
    segments, offsets, distance, _ = index.candidates(midpoint_xy, 50.0, 8)
    assert segment in segments
    at = list(segments).index(segment)
    assert distance[at] < 5.0
    assert 0.0 <= offsets[at] <= network.length_m[segment]
    assert np.all(np.diff(distance) >= 0) and np.all(distance <= 50.0)


def test_noisy_samples_of_known_paths_are_recovered(city):
    network, matcher = city
    traces = planned_traces(network, 25, np.random.default_rng(71))
    recovered = []
    for path, points in traces:
        result = matcher.match(Trace("t", points))
        assert result.breaks == 0
        segments = result.segments
        np.testing.assert_array_equal(network.path_turns(segments).shape, (len(segments) - 1,))  # connected
        recovered.append(route_match(network.length_m, path, segments))
    assert np.mean(recovered) >= 0.97


def test_outliers_are_skipped(city):
    network, matcher = city
    rng = np.random.default_rng(72)
    recovered, detected, planted = [], 0, 0
    for path, points in planned_traces(network, 25, rng):
        noisy, n_out = displace(points, 0.05, rng)
        result = matcher.match(Trace("t", noisy))
        recovered.append(route_match(network.length_m, path, result.segments))
        detected += result.outliers
        planted += n_out
    assert np.mean(recovered) >= 0.94
    assert 0 < detected <= planted  # some displaced points still lie on a plausible street of the grid


def test_standing_still_gaps_and_off_map_points(city):
    network, matcher = city
    rng = np.random.default_rng(73)
    ((path, points),) = planned_traces(network, 1, rng)
    still = np.repeat(points[:3], 4, axis=0)  # waiting at the start
    far = points[-1:] + np.array([[0.5, 0.5, 1.0]])  # 50 km away: no road
    trace = np.concatenate([still, points[3:], far])
    trace[:, 2] = np.arange(trace.shape[0]) * 15.0
    result = matcher.match(Trace("t", trace))
    assert result.stationary >= 9
    assert result.off_map == 1
    assert result.point_segment[-1] == -1
    assert route_match(network.length_m, path, result.segments) > 0.9
    # A jump that no car could make in the time given: the trace splits into two pieces.
    candidates = planned_traces(network, 12, rng)
    xy_end = matcher.index.to_xy(points[-1, :2])
    far = max(candidates, key=lambda c: np.linalg.norm(matcher.index.to_xy(c[1][0, :2]) - xy_end))[1]
    gap = np.linalg.norm(matcher.index.to_xy(far[0, :2]) - xy_end)
    assert gap > 2500.0
    glued = np.concatenate([points, far])
    glued[: len(points), 2] = np.arange(len(points)) * 15.0
    glued[len(points) :, 2] = glued[len(points) - 1, 2] + 1.0 + np.arange(len(far)) * 15.0
    split = matcher.match(Trace("g", glued))
    assert split.breaks == 1 and len(split.pieces) == 2
    assert route_match(network.length_m, path, split.pieces[0].segments) > 0.9
    # The break is named: where, and why (a jump no car makes in 1 s).
    (gap_break,) = split.break_points
    assert gap_break.reason == "too_fast"
    assert gap_break.after == split.pieces[0].point_indices[-1] >= len(points) - 2  # its last point may stand
    assert gap_break.before == split.pieces[1].point_indices[0] == len(points)
    # The same jump with points off the map between the two pieces: an off-map break.
    away = np.concatenate([points, points[-1:] + np.array([[0.5, 0.5, 1.0]]), far])
    away[:, 2] = np.arange(away.shape[0]) * 15.0
    (off_break,) = matcher.match(Trace("o", away)).break_points
    assert off_break.reason == "off_map" and off_break.before == len(points) + 1  # after the point off the map


@pytest.mark.parametrize("burst", [1, 2, 3])
def test_a_glitch_that_jumps_kilometres_away_and_back_is_outliers_not_pieces(city, burst):
    """Real Porto traces jump ~6 km for a point or two and come back (15 s apart): the points of such a burst
    are outliers of one piece; the same jump that stays away (more points out of reach, going on together)
    breaks the trace, ending and starting where it did; online matching agrees with batch in both."""
    from models.matching.hmm import OnlineMatcher

    network, matcher = city
    rng = np.random.default_rng(79)
    ((path, points),) = planned_traces(network, 1, rng)
    middle = points.shape[0] // 2
    away = max(planned_traces(network, 12, rng), key=lambda c: np.linalg.norm(c[1][0, :2] - points[middle, :2]))[1]
    assert np.linalg.norm(matcher.index.to_xy(away[0, :2]) - matcher.index.to_xy(points[middle, :2])) > 2500.0
    glitched = np.concatenate([points[:middle], away[:burst], points[middle:]])
    glitched[:, 2] = np.arange(glitched.shape[0]) * 15.0
    result = matcher.match(Trace("g", glitched))
    assert (result.breaks, len(result.pieces), result.outliers) == (0, 1, burst)
    assert (result.point_segment[middle : middle + burst] == -1).all()
    assert route_match(network.length_m, path, result.segments) > 0.9
    online = OnlineMatcher(matcher)
    for p in glitched:
        online.push(*p)
    np.testing.assert_array_equal(online.finish().point_segment, result.point_segment)
    # Staying away: more points than a glitch, the trace does not come back.
    moved = np.concatenate([points[:middle], away[: burst + 3]])
    moved[:, 2] = np.arange(moved.shape[0]) * 15.0
    split = matcher.match(Trace("m", moved))
    assert split.breaks == 1 and split.outliers == 0
    assert split.break_points[0].before == split.pieces[1].point_indices[0] == middle
    online = OnlineMatcher(matcher)
    for p in moved:
        online.push(*p)
    finished = online.finish()
    assert finished.break_points == split.break_points
    np.testing.assert_array_equal(finished.point_segment, split.point_segment)


def test_a_long_run_off_the_map_breaks_the_trace_instead_of_inventing_a_route(city):
    """Points that leave the map for a while (a road the extract lacks) split the trace into the pieces
    either side, named off_map; one point off the map is an outlier and glues as before."""
    network, matcher = city
    ((path, points),) = planned_traces(network, 1, np.random.default_rng(76), interval_s=5.0)
    half = points.shape[0] // 2
    away = points[half : half + 4].copy()
    away[:, 1] += np.degrees(3000.0 / EARTH_RADIUS_M)  # 3 km north of where the car is: no road there
    trace = np.concatenate([points[:half], away, points[half + 4 :]])
    result = matcher.match(Trace("off", trace))
    assert [b.reason for b in result.break_points] == ["off_map"]
    assert result.break_points[0].before == half + 4
    matched = np.concatenate([piece.segments for piece in result.pieces])
    assert route_match(network.length_m, path, matched) > 0.85
    invented = np.setdiff1d(matched, path)
    assert network.length_m[invented].sum() < 0.05 * network.length_m[path].sum()
    spike = np.concatenate([points[:half], away[:1], points[half + 1 :]])
    assert matcher.match(Trace("spike", spike)).breaks == 0


def test_porto_synthetic_truth():
    from app.io.osm import read_osm

    network, _ = read_osm(require_shared("porto/porto.osm.pbf"))
    matcher = MapMatcher(network, MatcherConfig())
    rng = np.random.default_rng(74)
    traces = planned_traces(network, 30, rng)
    clean = [route_match(network.length_m, p, matcher.match(Trace("t", x)).segments) for p, x in traces]
    noisy = [
        route_match(network.length_m, p, matcher.match(Trace("t", displace(x, 0.05, rng)[0])).segments)
        for p, x in traces
    ]
    assert np.mean(clean) >= 0.97
    assert np.mean(noisy) >= 0.94


@pytest.mark.parametrize("name", ["issue-70", "issue-13"])
def test_real_gpx_tracks_match_within_30_m(name):
    from app.io.osm import read_osm
    from app.io.traces import read_gpx

    network, _ = read_osm(require_shared(f"gpx/{name}.osm.gz"))
    trace = read_gpx(require_shared(f"gpx/{name}.gpx")).traces[0]
    result = MapMatcher(network).match(trace)
    assert result.breaks == 0 and result.off_map == 0 and result.outliers == 0
    line = path_polyline(network, result.segments)
    distance = distance_to_polyline(SegmentGeometryIndex(network), trace.points[:, :2], line)
    assert distance.max() <= 30.0


def test_online_matching_agrees_with_batch(city):
    from models.matching.hmm import OnlineMatcher

    network, matcher = city
    rng = np.random.default_rng(75)
    for _, points in planned_traces(network, 10, rng):
        noisy, _ = displace(points, 0.05, rng)
        batch = matcher.match(Trace("t", noisy))
        online = OnlineMatcher(matcher)
        currents = []
        for n, p in enumerate(noisy, start=1):
            currents.append(online.push(*p))
            # After every 4th point: the current piece's path, as the batch match of the points so far assembles
            # the piece (its settled prefix and the rest), ending on the current segment.
            path = online.path_so_far()
            if currents[-1] is not None and (n % 4 == 0 or n == len(noisy)):
                assert path[-1] == currents[-1]
                so_far = matcher.match(Trace("t", noisy[:n]))
                assert any(np.array_equal(path, piece.segments) for piece in so_far.pieces)
        assert currents[-1] is not None
        np.testing.assert_array_equal(online.path_so_far()[:1], batch.segments[:1])
        result = online.finish()
        np.testing.assert_array_equal(result.segments, batch.segments)
        np.testing.assert_array_equal(result.point_segment, batch.point_segment)
        assert (result.outliers, result.breaks, result.stationary) == (batch.outliers, batch.breaks, batch.stationary)
        assert len(currents) == len(noisy)
    # On clean traces the live (filtered, not yet smoothed) current segment is on the true path.
    shares = []
    for path, points in planned_traces(network, 10, rng):
        online = OnlineMatcher(matcher)
        live = [online.push(*p) for p in points]
        shares.append(np.isin([c for c in live if c is not None], path).mean())
    assert np.mean(shares) > 0.8, shares


def test_online_and_batch_agree_on_porto_trips():
    from app.io.osm import read_osm
    from app.io.traces import read_traces
    from models.matching.hmm import OnlineMatcher

    network, _ = read_osm(require_shared("porto/porto.osm.pbf"))
    traces = read_traces(require_shared("porto/trips_2013-07-01.csv"), "porto").traces[:60]
    matcher = MapMatcher(network)
    for trace in traces:
        batch = matcher.match(trace)
        online = OnlineMatcher(matcher)
        for lon, lat, t in trace.points:
            online.push(lon, lat, t)
        result = online.finish()
        assert [p.segments.tolist() for p in result.pieces] == [p.segments.tolist() for p in batch.pieces]


def test_pruned_viterbi_step_equals_the_full_transition_matrix(city):
    """The compiled step bounds each source's search by what it could still win; the result must be the
    argmax over the complete (p, c) matrix of route distances."""
    from models.matching.viterbi import Candidates, route_row, viterbi_step

    network, matcher = city
    rng = np.random.default_rng(5)
    index = matcher.index
    checked = 0
    for _ in range(60):
        a = index.to_xy(network.geometry(int(rng.integers(network.n_segments))))[0] + rng.normal(0, 10, 2)
        b = a + rng.normal(0, 120, 2)
        sources, source_offsets, _, source_xy = index.candidates(a, 50.0, 8)
        targets, target_offsets, _, target_xy = index.candidates(b, 50.0, 8)
        if sources.size == 0 or targets.size == 0:
            continue
        score = rng.normal(-20, 4, sources.size)
        score[rng.random(sources.size) < 0.2] = -np.inf
        gc, bound, beta, backtrack = float(np.linalg.norm(b - a)), 600.0, 50.0, matcher.config.backtrack_m
        to = Candidates(targets, target_offsets, target_xy, np.zeros(targets.size))
        full = np.empty((sources.size, targets.size))
        for i in range(sources.size):
            route_row(
                matcher._roads, matcher._work, int(sources[i]), float(source_offsets[i]), to, bound, backtrack, full[i]
            )
        total = score[:, None] - np.abs(full - gc) / beta - np.log(beta)
        best, best_total, _ = viterbi_step(
            matcher._roads, matcher._work, Candidates(sources, source_offsets, source_xy, score), to, gc, bound, beta,
            backtrack, np.full(targets.size, -np.inf),
        )  # fmt: skip
        expected = total.max(axis=0)
        reachable = np.isfinite(expected)
        assert np.array_equal(np.isfinite(best_total), reachable)
        np.testing.assert_allclose(best_total[reachable], expected[reachable], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(best[reachable], total.argmax(axis=0)[reachable])
        checked += int(reachable.sum())
    assert checked > 100


def drive_with_drifting_stops(network, path, rng, *, stops=3, sigma_m=4.0):
    """(n, 3) 1 Hz GPS points of a drive along ``path`` that stops ``stops`` times, each for 10–60 s, while its
    GPS drifts 10–40 m backwards along the segment it stands on and comes back, and the offsets of
    the stops on their segments are at least the drift, so the true position never leaves the segment."""
    line = path_polyline(network, path)
    step = haversine_m(line[:-1, 0], line[:-1, 1], line[1:, 0], line[1:, 1])
    distance = np.concatenate([[0.0], np.cumsum(step)])
    along = np.arange(0.0, distance[-1], 8.0)  # 8 m/s
    starts = np.concatenate([[0.0], np.cumsum(network.length_m[path])])
    pieces, last = [], 0
    for k in np.sort(rng.choice(np.arange(10, along.shape[0] - 10), size=stops, replace=False)):
        drift, duration = rng.uniform(10.0, 40.0), int(rng.integers(10, 61))
        into = along[k] - starts[np.searchsorted(starts, along[k], side="right") - 1]
        if into < drift + 5.0:
            continue  # too near the segment's start for this drift
        pieces.append(along[last:k])
        pieces.append(along[k] - drift * np.sin(np.pi * np.arange(duration) / duration))
        last = k
    pieces.append(along[last:])
    at = np.concatenate(pieces)
    lon, lat = np.interp(at, distance, line[:, 0]), np.interp(at, distance, line[:, 1])
    noise = rng.normal(0.0, sigma_m, (at.shape[0], 2))
    lat = lat + np.degrees(noise[:, 1] / EARTH_RADIUS_M)
    lon = lon + np.degrees(noise[:, 0] / (EARTH_RADIUS_M * np.cos(np.radians(lat))))
    return np.column_stack([lon, lat, np.arange(at.shape[0], dtype=np.float64)])


def test_stops_whose_gps_drifts_backwards_stay_on_their_segment(city):
    network, matcher = city
    rng = np.random.default_rng(15)
    planner = RoutePlanner(network, travel_time_s(network)[network.turn_targets])
    recovered, breaks = [], 0
    for origin, goal in sample_od_pairs(network, 30, rng, min_distance_m=1500.0):
        path = planner.route(int(origin), int(goal)).segments
        result = matcher.match(Trace("stops", drive_with_drifting_stops(network, path, rng)))
        breaks += result.breaks
        matched = np.concatenate([piece.segments for piece in result.pieces])
        recovered.append(route_match(network.length_m, path, matched))
    assert breaks == 0
    assert np.mean(recovered) >= 0.99


def _same_match(a, b) -> None:
    assert len(a.pieces) == len(b.pieces)
    for x, y in zip(a.pieces, b.pieces, strict=True):
        np.testing.assert_array_equal(x.segments, y.segments)
        np.testing.assert_array_equal(x.point_indices, y.point_indices)
    np.testing.assert_array_equal(a.point_segment, b.point_segment)
    np.testing.assert_array_equal(a.point_offset, b.point_offset)
    np.testing.assert_array_equal(a.point_distance, b.point_distance)
    assert (a.outliers, a.breaks, a.off_map, a.stationary) == (b.outliers, b.breaks, b.off_map, b.stationary)
    assert a.break_points == b.break_points


def test_settling_as_it_goes_gives_exactly_the_whole_trace_match(city):
    """Decoding the agreed start of a piece every few points (bounded memory) changes nothing: outliers,
    stops, gaps and a glued jump included; batch and online alike; and the layers held stay few."""
    from models.matching.hmm import OnlineMatcher

    network, _ = city
    whole = MapMatcher(network, MatcherConfig(settle_after=10**9))
    eager = MapMatcher(network, MatcherConfig(settle_after=4))
    rng = np.random.default_rng(77)
    traces = [points for _, points in planned_traces(network, 12, rng, interval_s=5.0)]
    traces += [displace(points, 0.08, rng)[0] for _, points in planned_traces(network, 12, rng)]
    od = sample_od_pairs(network, 6, rng, min_distance_m=1500.0)
    planner = RoutePlanner(network, travel_time_s(network)[network.turn_targets])
    traces += [drive_with_drifting_stops(network, planner.route(int(o), int(g)).segments, rng) for o, g in od]
    glued = np.concatenate([traces[0], traces[1]])
    glued[:, 2] = np.arange(glued.shape[0]) * 5.0
    traces.append(glued)
    for points in traces:
        expected = whole.match(Trace("t", points))
        _same_match(eager.match(Trace("t", points)), expected)
        online = OnlineMatcher(eager)
        held = 0
        for n, (x, y, t) in enumerate(points, start=1):
            online.push(x, y, t)
            held = max(held, len(online._layers[-1]))
            if n % 37 == 0 or n == len(points):  # the current piece's path, settled prefix included
                so_far = whole.match(Trace("t", points[:n]))
                path = online.path_so_far()
                assert path.shape[0] == 0 or any(np.array_equal(path, piece.segments) for piece in so_far.pieces)
        _same_match(online.finish(), expected)
        assert held <= 64  # settled every 4 points: only an unsettled tail is held
    assert max(t.shape[0] for t in traces) > 300
