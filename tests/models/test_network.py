import numpy as np
import pytest

from models.errors import EmptyNetworkError, NetworkError
from models.network.roads import largest_strong_component
from tests.models.tiny import network_from_links, two_way

CROSS = {"C": (0.0, 0.0), "N": (0.0, 100.0), "E": (100.0, 0.0), "S": (0.0, -100.0), "W": (-100.0, 0.0)}


def cross_links():
    return [
        *two_way("W", "C", way=1),
        *two_way("C", "E", way=2),
        *two_way("C", "N", way=3),
        *two_way("C", "S", way=4),
    ]


def successors(network, seg, segment_of):
    names = {v: k for k, v in segment_of.items()}
    return sorted(names[int(t)] for t in network.successors(seg))


def test_turns_connect_every_segment_into_the_junction_with_every_one_out():
    network, report, seg = network_from_links(CROSS, cross_links())
    assert network.n_segments == 8
    assert successors(network, seg["W", "C"], seg) == [("C", "E"), ("C", "N"), ("C", "S"), ("C", "W")]
    # Out at a dead end only the U-turn is left.
    assert successors(network, seg["C", "N"], seg) == [("N", "C")]
    assert report.turns == network.n_turns == 4 * 4 + 4
    # CSR invariants: sources sorted, every turn joins segments that meet.
    assert np.all(np.diff(network.turn_sources) >= 0)
    np.testing.assert_array_equal(
        network.segment_end_node[network.turn_sources], network.segment_start_node[network.turn_targets]
    )


def test_turn_angles_are_signed_left_positive():
    network, _, seg = network_from_links(CROSS, cross_links())
    start = network.turn_offsets[seg["W", "C"]]
    angle = {}
    for j in range(start, network.turn_offsets[seg["W", "C"] + 1]):
        angle[int(network.turn_targets[j])] = float(network.turn_angles[j])
    assert angle[seg["C", "E"]] == pytest.approx(0.0, abs=0.5)
    assert angle[seg["C", "N"]] == pytest.approx(90.0, abs=0.5)
    assert angle[seg["C", "S"]] == pytest.approx(-90.0, abs=0.5)
    assert abs(angle[seg["C", "W"]]) == pytest.approx(180.0, abs=0.5)


@pytest.mark.parametrize(("policy", "expected_turns"), [("all", 20), ("dead_ends", 16), ("none", 12)])
def test_u_turn_policy(policy, expected_turns):
    network, report, seg = network_from_links(CROSS, cross_links(), u_turns=policy)
    assert network.n_turns == expected_turns
    assert report.u_turns_dropped == 20 - expected_turns
    u_turns = int(network.turn_is_u.sum())
    assert u_turns == {"all": 8, "dead_ends": 4, "none": 0}[policy]
    if policy == "dead_ends":  # the four dead ends keep theirs, the junction loses its four
        assert successors(network, seg["C", "N"], seg) == [("N", "C")]
        assert ("C", "W") not in successors(network, seg["W", "C"], seg)


def test_no_and_only_restrictions_remove_the_right_turns():
    restrictions = [(1, "C", 3, "no"), (4, "C", 3, "only"), (2, "C", 2, "no"), (9, "C", 3, "no")]
    network, report, seg = network_from_links(CROSS, cross_links(), restrictions=restrictions)
    assert successors(network, seg["W", "C"], seg) == [("C", "E"), ("C", "S"), ("C", "W")]  # no left
    assert successors(network, seg["S", "C"], seg) == [("C", "N")]  # only straight on
    assert ("C", "E") not in successors(network, seg["E", "C"], seg)  # no U-turn
    assert report.restrictions_applied == 3
    assert report.restrictions_unmatched == 1  # way 9 does not exist
    assert report.turns_restricted == 1 + 3 + 1


def test_arrays_are_read_only_and_the_version_is_a_content_hash():
    network, _, _ = network_from_links(CROSS, cross_links())
    with pytest.raises(ValueError):
        network.length_m[0] = 1.0
    again, _, _ = network_from_links(CROSS, cross_links())
    assert again.version == network.version
    moved = dict(CROSS, N=(0.0, 101.0))
    assert network_from_links(moved, cross_links())[0].version != network.version
    assert network_from_links(CROSS, cross_links(), driving_side="left")[0].version != network.version


def test_lengths_follow_the_geometry():
    network, _, _seg = network_from_links(CROSS, cross_links())
    np.testing.assert_allclose(network.length_m, 100.0, rtol=1e-3)


def test_largest_strong_component_drops_one_way_spurs():
    nodes = {**CROSS, "X": (200.0, 0.0), "Y": (300.0, 0.0)}
    links = [*cross_links(), ("E", "X", {"way": 5, "oneway": True}), *two_way("X", "Y", way=6)]
    network, _, _seg = network_from_links(nodes, links)
    core, report = largest_strong_component(network)
    assert report.segments_dropped == 3  # E→X can never be left backwards, X↔Y never reached back
    assert core.n_segments == 8
    assert report.components >= 2
    assert report.km_dropped == pytest.approx(0.3, rel=1e-2)
    # Still a valid network, whose nodes are compacted and whose turns stay within it.
    assert core.n_nodes == 5
    assert core.turn_targets.max() < core.n_segments
    np.testing.assert_array_equal(core.segment_end_node[core.turn_sources], core.segment_start_node[core.turn_targets])


def test_subnetwork_keeps_geometry_aligned():
    network, _, seg = network_from_links(CROSS, cross_links())
    keep = np.zeros(network.n_segments, dtype=bool)
    keep[[seg["W", "C"], seg["C", "E"]]] = True
    sub = network.subnetwork(keep)
    assert sub.n_segments == 2 and sub.n_turns == 1
    np.testing.assert_array_equal(sub.geometry(1), network.geometry(seg["C", "E"]))


def test_inconsistent_arrays_are_rejected():
    network, _, _ = network_from_links(CROSS, cross_links())
    arrays = network.arrays()
    bad = dict(arrays, turn_targets=np.roll(arrays["turn_targets"], 1).astype(np.int32))
    with pytest.raises(NetworkError, match="do not meet"):
        type(network)(**bad)
    with pytest.raises(NetworkError, match="length_m"):
        type(network)(**dict(arrays, length_m=arrays["length_m"][:-1]))


def test_empty_input_is_an_error():
    with pytest.raises(EmptyNetworkError):
        network_from_links(CROSS, [])


def test_weak_and_all_components_keep_roads_that_only_lead_out_and_unreachable_goals_get_no_mass():
    """A square with a one-way road leading out of it (a sink, as at an extract's clipped edge) and one
    leading in: "strong" drops both, "weak" and "all" keep them; on the kept network Z and the destination
    posterior stay finite — a goal out of reach has probability 0, not NaN — and a route to it is refused."""
    from models.maxent.graph import TurnGraph
    from models.maxent.inference import destination_log_posterior
    from models.network.features import turn_features
    from models.network.planning import NoRouteError, RoutePlanner
    from models.network.roads import keep_components
    from tests.models.test_partition import LINKS, SQUARE
    from tests.models.tiny import network_from_links

    nodes = {**SQUARE, "E": (200.0, 0.0), "F": (-100.0, 100.0)}
    links = [*LINKS, ("B", "E", {"way": 8, "oneway": True}), ("F", "D", {"way": 9, "oneway": True})]
    network, _, seg = network_from_links(nodes, links)
    strong, dropped = keep_components(network, "strong")
    assert dropped.segments_dropped == 2 and strong.n_segments == network.n_segments - 2
    weak, report = keep_components(network, "weak")
    assert weak.n_segments == network.n_segments and report.segments_dropped == 0 and report.kept == "weak"
    assert keep_components(network, "all")[0].n_segments == network.n_segments
    with pytest.raises(ValueError, match="unknown component"):
        keep_components(network, "most")
    graph = TurnGraph(weak, turn_features(weak))
    theta = graph.theta_from({"length_km": -5.0, "constant": -1.0})
    solver = graph.solver(theta)
    origin, current = seg["A", "B"], seg["B", "C"]
    sink, source = seg["B", "E"], seg["F", "D"]
    log_from_origin, log_from_current = solver.log_z_from(origin), solver.log_z_from(current)
    assert np.isfinite(log_from_origin[sink]) and not np.isfinite(log_from_origin[source])
    prior = np.full(weak.n_segments, 1.0 / weak.n_segments)
    posterior = np.exp(destination_log_posterior(np.log(prior), log_from_origin, log_from_current))
    assert np.all(np.isfinite(posterior)) and posterior.sum() == pytest.approx(1.0)
    assert posterior[source] == 0.0 and posterior[sink] > 0.0  # the spur in is behind; the one out ahead
    planner = RoutePlanner(weak, -graph.rewards(theta))
    with pytest.raises(NoRouteError):
        planner.route(origin, source)
    assert planner.route(origin, sink).segments[-1] == sink


def test_a_paths_points_are_its_segments_polylines_with_each_junction_once():
    from models.network.synthetic import synthetic_city

    network, _ = synthetic_city(400, np.random.default_rng(6))
    rng = np.random.default_rng(7)
    for length in (1, 2, 3, 17):
        segments = [int(rng.integers(network.n_segments))]
        while len(segments) < length:
            segments.append(int(rng.choice(network.successors(segments[-1]))))
        pieces = [network.geometry(s) for s in segments]
        expected = np.concatenate([pieces[0], *(piece[1:] for piece in pieces[1:])])
        np.testing.assert_array_equal(network.path_points(np.array(segments)), expected)
    assert network.path_points(np.zeros(0, dtype=np.int64)).shape == (0, 2)
