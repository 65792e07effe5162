import bz2
import gzip
import shutil

import numpy as np
import osmium
import pytest

from app.io.osm import OsmImportError, read_osm
from models.network.features import TURN_TYPES, turn_features
from models.network.roads import CONTROL_SIGNALS, CONTROL_STOP, ROAD_CLASS_INDEX
from tests.conftest import require_shared


def segments_by_osm(network):
    """(way id, from OSM node, to OSM node) -> segment index."""
    ids = network.node_ids
    return {
        (int(w), int(ids[a]), int(ids[b])): s
        for s, (w, a, b) in enumerate(
            zip(network.way_id, network.segment_start_node, network.segment_end_node, strict=True)
        )
    }


def successor_keys(network, segment, keys):
    names = {v: k for k, v in keys.items()}
    return sorted(names[int(t)] for t in network.successors(segment))


@pytest.fixture
def crossroads(osm_fixture):
    network, report = read_osm(osm_fixture("crossroads.osm"), keep_largest_component=False)
    return network, report, segments_by_osm(network)


def test_drivable_ways_and_directions(crossroads):
    network, report, seg = crossroads
    assert report.ways_excluded == {"not_drivable": 1, "access": 1, "reversible": 1, "area": 1}
    assert sorted(seg) == sorted(
        [
            (101, 1, 2),
            (101, 2, 1),
            (102, 2, 3),
            (102, 3, 2),
            (103, 2, 4),
            (103, 4, 2),
            (104, 2, 5),
            (104, 5, 2),
            (105, 2, 9),  # oneway=yes
            (106, 2, 10),  # oneway=-1 on a way drawn 10 -> 2
            (109, 5, 3),
            (109, 3, 5),  # access=no but motorcar=yes
            (111, 9, 3),
            (112, 3, 10),
        ]
    )
    assert network.oneway[seg[105, 2, 9]] and network.oneway[seg[106, 2, 10]]
    assert not network.oneway[seg[101, 1, 2]]
    # The one-way drawn backwards runs from the junction: its geometry starts at node 2.
    np.testing.assert_allclose(network.geometry(seg[106, 2, 10])[0], [-8.6100, 41.1500])


def test_speeds_lanes_and_junction_control(crossroads):
    network, _, seg = crossroads
    assert network.maxspeed_kmh[seg[101, 1, 2]] == 30.0
    assert network.maxspeed_kmh[seg[104, 2, 5]] == 60.0  # maxspeed:forward
    assert network.maxspeed_kmh[seg[104, 5, 2]] == 40.0  # maxspeed:backward
    assert np.isnan(network.maxspeed_kmh[seg[102, 2, 3]])
    assert network.lanes[seg[103, 2, 4]] == 2 and network.lanes[seg[103, 4, 2]] == 2  # 4 lanes, two-way
    assert network.road_class[seg[103, 2, 4]] == ROAD_CLASS_INDEX["secondary"]
    # Signals 42 m before node 2, for eastbound traffic only.
    assert network.end_control[seg[101, 1, 2]] & CONTROL_SIGNALS
    assert not network.end_control[seg[101, 2, 1]] & CONTROL_SIGNALS
    # A stop sign on the junction node 5 controls every approach to it.
    assert network.end_control[seg[104, 2, 5]] & CONTROL_STOP
    assert network.end_control[seg[109, 3, 5]] & CONTROL_STOP
    assert not network.end_control[seg[104, 5, 2]] & CONTROL_STOP


def test_turn_restrictions(crossroads):
    network, report, seg = crossroads
    assert report.restrictions_read == 4  # the one excepting motorcars is not for us
    assert report.restrictions_unsupported == {"via_way": 1}
    assert report.build.restrictions_applied == 3
    # no_left_turn: eastbound from the west arm cannot go north.
    assert successor_keys(network, seg[101, 1, 2], seg) == [
        (101, 2, 1),
        (102, 2, 3),
        (104, 2, 5),
        (105, 2, 9),
        (106, 2, 10),
    ]
    # only_straight_on: northbound from the south arm must go north.
    assert successor_keys(network, seg[104, 5, 2], seg) == [(103, 2, 4)]
    # no_u_turn (except buses): westbound from the east arm cannot turn back east.
    assert (102, 2, 3) not in successor_keys(network, seg[102, 3, 2], seg)
    # The restriction for other vehicles leaves cars alone.
    assert (104, 2, 5) in successor_keys(network, seg[103, 4, 2], seg)


def test_turn_angle_classes(crossroads):
    network, _, seg = crossroads
    features = turn_features(network)

    def kind(source, target):
        j = next(
            j
            for j in range(network.turn_offsets[source], network.turn_offsets[source + 1])
            if network.turn_targets[j] == target
        )
        hot = [name for name in TURN_TYPES if features.column(name)[j] == 1.0]
        return hot[0] if hot else "straight"

    east = seg[101, 1, 2]
    assert kind(east, seg[102, 2, 3]) == "straight"
    assert kind(east, seg[105, 2, 9]) == "turn_slight"
    assert kind(east, seg[104, 2, 5]) == "turn_right"
    assert kind(east, seg[106, 2, 10]) == "turn_sharp_right"
    assert kind(east, seg[101, 2, 1]) == "turn_u"
    west = seg[102, 3, 2]
    assert kind(west, seg[103, 2, 4]) == "turn_right"
    assert kind(west, seg[104, 2, 5]) == "turn_left"


def test_ways_are_split_at_shared_nodes_and_at_missing_nodes(osm_fixture):
    network, report = read_osm(osm_fixture("split.osm"), keep_largest_component=False)
    seg = segments_by_osm(network)
    assert sorted(seg) == sorted(
        [
            (1, 1, 3),
            (1, 3, 1),
            (1, 3, 5),
            (1, 5, 3),
            (2, 6, 3),
            (2, 3, 6),
            (2, 3, 7),
            (2, 7, 3),
            (3, 5, 8),
            (3, 8, 5),
            (4, 11, 12),
            (4, 12, 11),
        ]
    )
    assert sorted(network.node_ids.tolist()) == [1, 3, 5, 6, 7, 8, 11, 12]  # 2 and 4 lie inside segments
    assert len(network.geometry(seg[1, 1, 3])) == 3
    np.testing.assert_allclose(network.geometry(seg[1, 5, 3])[1], [-8.6170, 41.1499])  # reversed, via 4
    assert report.missing_node_refs == 1
    # Strongly connected core: the piece of way 4 beyond the missing node is cut off.
    core, core_report = read_osm(osm_fixture("split.osm"))
    assert core.n_segments == 10 and core_report.component.segments_dropped == 2


def test_roundabouts_and_motorways_are_one_way(osm_fixture):
    network, _ = read_osm(osm_fixture("roundabout.osm"), keep_largest_component=False)
    seg = segments_by_osm(network)
    ring = {k for k in seg if k[0] == 1}
    assert ring == {(1, 1, 2), (1, 2, 3), (1, 3, 4), (1, 4, 1)}
    assert all(network.roundabout[seg[k]] and network.oneway[seg[k]] for k in ring)
    assert successor_keys(network, seg[11, 11, 1], seg) == [(1, 1, 2), (11, 1, 11)]
    assert (21, 21, 22) in seg and (21, 22, 21) not in seg  # motorway: implied one-way
    assert (22, 23, 24) in seg and (22, 24, 23) in seg  # unless tagged oneway=no


@pytest.mark.parametrize("suffix", [".osm.gz", ".osm.bz2", ".osm.pbf"])
def test_every_file_format_gives_the_same_network(osm_fixture, tmp_path, suffix):
    source = osm_fixture("crossroads.osm")
    target = tmp_path / f"crossroads{suffix}"
    if suffix == ".osm.gz":
        target.write_bytes(gzip.compress(source.read_bytes()))
    elif suffix == ".osm.bz2":
        target.write_bytes(bz2.compress(source.read_bytes()))
    else:
        with osmium.SimpleWriter(str(target)) as writer:
            for obj in osmium.FileProcessor(str(source)):
                writer.add(obj)
    expected, _ = read_osm(source)
    network, _ = read_osm(target)
    assert network.version == expected.version


def test_unreadable_input_is_a_clear_error(tmp_path, osm_fixture):
    with pytest.raises(OsmImportError, match="no such file"):
        read_osm(tmp_path / "missing.osm.pbf")
    wrong = tmp_path / "roads.txt"
    shutil.copy(osm_fixture("split.osm"), wrong)
    with pytest.raises(OsmImportError, match="not an OSM file"):
        read_osm(wrong)
    garbage = tmp_path / "garbage.osm"
    garbage.write_text("this is not XML")
    with pytest.raises(OsmImportError, match="cannot read OSM data"):
        read_osm(garbage)
    empty = tmp_path / "empty.osm"
    empty.write_text('<?xml version="1.0"?><osm version="0.6"><node id="1" lat="0" lon="0"/></osm>')
    with pytest.raises(OsmImportError, match="no drivable ways"):
        read_osm(empty)


@pytest.fixture(scope="module")
def porto():
    path = require_shared("porto/porto.osm.pbf")
    return read_osm(path)


def test_porto_imports_as_a_strongly_connected_core(porto):
    network, report = porto
    # The issue expects about 37k segments and 85k turns after keeping the strongly connected core.
    assert 33_000 < network.n_segments < 41_000
    assert 75_000 < network.n_turns < 95_000
    assert report.component.segments_dropped < 0.05 * network.n_segments
    assert report.restrictions_read == 0  # the extract has no relations
    lon0, lat0, lon1, lat1 = network.bbox
    assert -8.71 < lon0 < lon1 < -8.51 and 41.11 < lat0 < lat1 < 41.20
    features = turn_features(network)
    assert np.all(np.isfinite(features.values))
    assert np.linalg.matrix_rank(features.values) == features.values.shape[1]


def test_porto_version_is_stable_across_imports(porto):
    again, _ = read_osm(require_shared("porto/porto.osm.pbf"))
    assert again.version == porto[0].version


@pytest.mark.parametrize("name", ["issue-70", "issue-13"])
def test_gpx_fixture_maps_import(name):
    network, report = read_osm(require_shared(f"gpx/{name}.osm.gz"))
    assert network.n_segments > 50
    assert network.n_turns > network.n_segments
    assert report.component.segments_kept == network.n_segments
