import numpy as np

from models.network.geo import LocalProjection, haversine_m, offset_lonlat


def test_local_projection_round_trips_and_agrees_with_great_circle_distance():
    projection = LocalProjection(-8.61, 41.15)
    rng = np.random.default_rng(0)
    lonlat = np.stack([-8.61 + rng.uniform(-0.2, 0.2, 200), 41.15 + rng.uniform(-0.15, 0.15, 200)], axis=1)
    xy = projection.to_xy(lonlat)
    np.testing.assert_allclose(projection.to_lonlat(xy), lonlat, atol=1e-12)
    planar = np.linalg.norm(xy[1:] - xy[:-1], axis=1)
    sphere = haversine_m(lonlat[:-1, 0], lonlat[:-1, 1], lonlat[1:, 0], lonlat[1:, 1])
    assert np.max(np.abs(planar / sphere - 1.0)) < 0.005  # within a city
    lon, lat = offset_lonlat(-8.61, 41.15, [1000.0], [0.0])
    assert abs(float(haversine_m(-8.61, 41.15, lon[0], lat[0])) - 1000.0) < 1.0
