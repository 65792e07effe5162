import math

import numpy as np
import pytest

from models.network.features import (
    DEFAULT_SPEED_KMH,
    FEATURE_NAMES,
    TURN_TYPES,
    parse_maxspeed,
    turn_features,
)
from models.network.roads import CONTROL_SIGNALS, CONTROL_STOP
from models.network.synthetic import synthetic_city
from tests.models.tiny import network_from_links


@pytest.mark.parametrize(
    ("value", "kmh"),
    [
        ("50", 50.0),
        ("50 km/h", 50.0),
        ("80kmh", 80.0),
        ("30 mph", 48.28032),
        ("30mph", 48.28032),
        ("10 knots", 18.52),
        ("PT:urban", 50.0),
        ("PT:rural", 90.0),
        ("PT:motorway", 120.0),
        ("FR:rural", 80.0),
        ("GB:nsl_single", 96.56064),
        ("DE:zone30", 30.0),
        ("DE:zone:20", 20.0),
        ("RU:living_street", 20.0),
        ("walk", 7.0),
        ("50;30", 50.0),
        ("  60 ", 60.0),
        ("12,5", 12.5),
    ],
)
def test_parse_maxspeed_understands_common_values(value, kmh):
    assert parse_maxspeed(value) == pytest.approx(kmh, rel=1e-6)


@pytest.mark.parametrize("value", [None, "", "none", "signals", "variable", "fast", "0", "XX:nowhere"])
def test_parse_maxspeed_gives_nan_without_a_number(value):
    assert math.isnan(parse_maxspeed(value))


# A junction C entered from the west; arms at known headings (east_m, north_m).
JUNCTION = {
    "W": (-200.0, 0.0),
    "C": (0.0, 0.0),
    "E": (150.0, 0.0),  # straight
    "NE": (100.0, 100.0),  # 45° left: slight
    "N": (0.0, 120.0),  # left
    "NW": (-100.0, 100.0),  # 135° left: sharp left
    "S": (0.0, -120.0),  # right
    "SW": (-100.0, -100.0),  # 135° right: sharp right
    "SE": (100.0, -30.0),  # about 17° right: straight
}


def junction_network(driving_side="right"):
    links = [("W", "C", {"control": CONTROL_SIGNALS | CONTROL_STOP, "way": 1}), ("C", "W", {"way": 1})]
    for arm, attributes in [
        ("E", {"cls": "primary", "maxspeed": 60.0, "lanes": 2}),
        ("NE", {"cls": "motorway_link"}),
        ("N", {"cls": "living_street"}),
        ("NW", {"cls": "service", "lanes": 3}),
        ("S", {"cls": "residential", "maxspeed": 30.0}),
        ("SW", {"cls": "motorway", "maxspeed": 120.0}),
        ("SE", {"cls": "tertiary"}),
    ]:
        links.append(("C", arm, attributes))
    return network_from_links(JUNCTION, links, driving_side=driving_side)


def rows_from(network, features, source):
    rows = {}
    for j in range(network.turn_offsets[source], network.turn_offsets[source + 1]):
        rows[int(network.turn_targets[j])] = dict(zip(features.names, features.values[j], strict=True))
    return rows


def turn_type(row):
    hot = [name for name in TURN_TYPES if row[name] == 1.0]
    assert len(hot) <= 1
    return hot[0] if hot else "straight"


def test_turn_types_by_heading_change():
    network, _, seg = junction_network()
    rows = rows_from(network, turn_features(network), seg["W", "C"])
    expected = {
        "E": "straight",
        "NE": "turn_slight",
        "N": "turn_left",
        "NW": "turn_sharp_left",
        "S": "turn_right",
        "SW": "turn_sharp_right",
        "SE": "straight",
        "W": "turn_u",
    }
    assert {arm: turn_type(rows[seg["C", arm]]) for arm in expected} == expected


def test_left_hand_traffic_mirrors_left_and_right():
    network, _, seg = junction_network(driving_side="left")
    rows = rows_from(network, turn_features(network), seg["W", "C"])
    assert turn_type(rows[seg["C", "N"]]) == "turn_right"  # a kerb-side turn when driving on the left
    assert turn_type(rows[seg["C", "S"]]) == "turn_left"  # across oncoming traffic
    assert turn_type(rows[seg["C", "SW"]]) == "turn_sharp_left"


def test_segment_features_describe_the_entered_segment():
    network, _, seg = junction_network()
    rows = rows_from(network, turn_features(network), seg["W", "C"])
    east = rows[seg["C", "E"]]
    km = network.length_m[seg["C", "E"]] / 1000.0
    assert east["length_km"] == pytest.approx(km)
    assert east["time_min"] == pytest.approx(km / 60.0 * 60.0)
    assert east["km_primary"] == pytest.approx(km)
    assert east["km_lanes_2"] == pytest.approx(km)
    assert east["km_speed_51_80"] == pytest.approx(km)
    north = rows[seg["C", "N"]]  # living street: default speed 10 km/h
    km_n = network.length_m[seg["C", "N"]] / 1000.0
    assert north["time_min"] == pytest.approx(km_n / DEFAULT_SPEED_KMH["living_street"] * 60.0)
    assert north["km_living_street"] == pytest.approx(km_n)
    assert north["km_speed_le30"] == pytest.approx(km_n)
    assert rows[seg["C", "NE"]]["km_link"] > 0
    assert rows[seg["C", "NW"]]["km_lanes_3plus"] > 0
    assert rows[seg["C", "SW"]]["km_motorway"] > 0 and rows[seg["C", "SW"]]["km_lanes_2"] > 0  # default 2
    assert rows[seg["C", "SW"]]["km_speed_gt80"] > 0
    # Residential is the reference class: no class column, only length.
    south = rows[seg["C", "S"]]
    assert sum(south[name] for name in FEATURE_NAMES if name.startswith("km_") and "speed" not in name) == 0
    for row in rows.values():  # junction control of the segment being left applies to every turn
        assert row["signals"] == 1.0 and row["stop"] == 1.0 and row["give_way"] == 0.0
        assert row["constant"] == 1.0
    back = rows_from(network, turn_features(network), seg["C", "W"])
    assert all(row["signals"] == 0.0 for row in back.values())


def test_feature_matrix_of_a_city_has_full_column_rank():
    # Linearly independent columns make the weights identifiable from data.
    network, _ = synthetic_city(3000, np.random.default_rng(3))
    features = turn_features(network)
    assert features.values.shape == (network.n_turns, len(FEATURE_NAMES))
    assert np.all(np.isfinite(features.values))
    used = features.values[:, features.values.any(axis=0)]
    assert np.linalg.matrix_rank(used) == used.shape[1]
    assert features.values.any(axis=0).sum() >= len(FEATURE_NAMES) - 2
