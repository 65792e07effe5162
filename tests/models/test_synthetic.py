import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components

from models.network.geo import haversine_m
from models.network.roads import CONTROL_GIVE_WAY, CONTROL_SIGNALS, CONTROL_STOP, ROAD_CLASS_INDEX
from models.network.synthetic import SIZE_TOLERANCE, synthetic_city


def test_same_seed_same_city_and_other_seed_other_city():
    a, _ = synthetic_city(2000, np.random.default_rng(11))
    b, _ = synthetic_city(2000, np.random.default_rng(11))
    c, _ = synthetic_city(2000, np.random.default_rng(12))
    assert a.version == b.version
    for name, array in a.arrays().items():
        np.testing.assert_array_equal(array, b.arrays()[name], err_msg=name)
    assert c.version != a.version


@pytest.mark.parametrize("size", [400, 3000, 20000])
def test_size_is_close_to_the_request(size):
    network, layout = synthetic_city(size, np.random.default_rng(0))
    assert abs(network.n_segments / size - 1.0) <= SIZE_TOLERANCE
    assert layout.component.segments_kept == network.n_segments


def test_city_is_strongly_connected_and_has_every_ingredient():
    network, layout = synthetic_city(6000, np.random.default_rng(5))
    n_components, _ = connected_components(network.turn_matrix(), directed=True, connection="strong")
    assert n_components == 1
    classes = set(network.road_class.tolist())
    for name in ("motorway", "motorway_link", "trunk", "primary", "secondary", "tertiary", "residential"):
        assert ROAD_CLASS_INDEX[name] in classes, name
    motorway = network.road_class == ROAD_CLASS_INDEX["motorway"]
    assert network.oneway[motorway].all()
    assert 0.05 < network.oneway[network.road_class == ROAD_CLASS_INDEX["residential"]].mean() < 0.6
    for bit in (CONTROL_SIGNALS, CONTROL_STOP, CONTROL_GIVE_WAY):
        assert (network.end_control & bit).any()
    assert layout.interchanges > 0 and layout.ring_nodes >= 32
    # Blocks are about the requested size.
    grid_streets = ~motorway & (network.road_class != ROAD_CLASS_INDEX["motorway_link"])
    grid_streets &= network.road_class != ROAD_CLASS_INDEX["trunk"]
    assert 80.0 < float(np.median(network.length_m[grid_streets])) < 140.0


@pytest.mark.parametrize("centre", [(139.767, 35.681), (-122.42, 37.77), (18.42, -33.92)])
def test_coordinates_are_real_lon_lat_around_any_centre(centre):
    network, _ = synthetic_city(1000, np.random.default_rng(1), centre=centre)
    lon0, lat0, lon1, lat1 = network.bbox
    assert lon0 < centre[0] < lon1 and lat0 < centre[1] < lat1
    corner_distance = float(haversine_m(lon0, lat0, lon1, lat1))
    assert 1_000.0 < corner_distance < 10_000.0
