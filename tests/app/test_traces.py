import numpy as np
import pytest

from app.io.traces import TraceReadError, read_traces
from tests.conftest import FIXTURES, require_shared

TRACES = FIXTURES / "traces"


def test_porto_csv_reads_good_trips_and_reports_bad_rows():
    result = read_traces(TRACES / "porto_sample.csv", "porto")
    assert [t.trip for t in result.traces] == ["1001", "1005"]  # the tab after the id is stripped
    first = result.traces[0]
    assert first.user == "20000001"
    np.testing.assert_array_equal(first.points[:, 2], 1372636858 + 15 * np.arange(3))
    np.testing.assert_allclose(first.points[0, :2], [-8.618643, 41.141412])
    reasons = {e.line: e.reason for e in result.errors}
    assert "no points" in reasons[3]
    assert "unreadable row" in reasons[4]
    assert "outside" in reasons[5]
    assert all(e.file.endswith("porto_sample.csv") for e in result.errors)


def test_plain_csv_groups_rows_into_trips():
    result = read_traces(TRACES / "plain.csv", "csv")
    by_trip = {t.trip: t for t in result.traces}
    assert set(by_trip) == {"t1"}
    assert by_trip["t1"].user == "alice"
    assert by_trip["t1"].points[2, 2] == pytest.approx(1372636845.0)  # ISO 8601 time
    messages = [str(e) for e in result.errors]
    assert any("times decrease" in m and "t2" in m for m in messages)
    assert any(":7:" in m and "t3" in m for m in messages)


def test_geojson_features_with_times():
    result = read_traces(TRACES / "trace.geojson", "geojson")
    by_trip = {t.trip: t for t in result.traces}
    assert set(by_trip) == {"a", "b"}
    np.testing.assert_array_equal(by_trip["a"].points[:, 2], [0, 15, 30])
    np.testing.assert_array_equal(by_trip["b"].points[:, 2], [100, 110])
    assert by_trip["a"].user == "u1"
    assert len(result.errors) == 1 and "Point" in result.errors[0].reason


def test_unreadable_files_are_clear_errors(tmp_path):
    with pytest.raises(TraceReadError, match="no such file"):
        read_traces(tmp_path / "nothing.gpx", "gpx")
    broken, wrong = tmp_path / "broken.gpx", tmp_path / "wrong.csv"
    broken.write_text("<gpx><trk>")
    wrong.write_text("a,b\n1,2\n")
    for path, fmt, message in (
        (broken, "gpx", "GPX"),
        (broken, "kml", "unknown trace format"),
        (wrong, "csv", "lon, lat, time"),
        (wrong, "porto", "Porto"),
    ):
        with pytest.raises(TraceReadError, match=message):
            read_traces(path, fmt)


@pytest.mark.parametrize(("name", "points"), [("issue-70", 17), ("issue-13", 29)])
def test_real_gpx_tracks(name, points):
    result = read_traces(require_shared(f"gpx/{name}.gpx"), "gpx")
    assert not result.errors
    assert [t.n_points for t in result.traces] == [points]
    assert np.all(np.diff(result.traces[0].points[:, 2]) >= 0)


def test_the_porto_trips_file_reads():
    result = read_traces(require_shared("porto/trips_2013-07-01.csv"), "porto")
    assert len(result.traces) + len(result.errors) == 1000
    assert len(result.traces) >= 990
    assert sum(t.n_points for t in result.traces) > 45_000


def test_compressed_files_read_like_plain_ones(tmp_path):
    import bz2
    import gzip

    plain = (TRACES / "plain.csv").read_bytes()
    expected = read_traces(TRACES / "plain.csv", "csv")
    for name, data in (("plain.csv.gz", gzip.compress(plain)), ("plain.csv.bz2", bz2.compress(plain))):
        (tmp_path / name).write_bytes(data)
        result = read_traces(tmp_path / name, "csv")
        assert [t.trip for t in result.traces] == [t.trip for t in expected.traces]  # named as the plain file's
        np.testing.assert_array_equal(result.traces[0].points, expected.traces[0].points)
        assert len(result.errors) == len(expected.errors)
    # recognised by content, not by name
    (tmp_path / "misnamed.csv").write_bytes(gzip.compress(plain))
    assert len(read_traces(tmp_path / "misnamed.csv", "csv").traces) == len(expected.traces)


def test_undecodable_and_truncated_files_are_clear_errors(tmp_path):
    import gzip

    (tmp_path / "latin.csv").write_bytes("lon,lat,time\n1,2,3 é\n".encode("latin-1"))
    with pytest.raises(TraceReadError, match="not UTF-8"):
        read_traces(tmp_path / "latin.csv", "csv")
    whole = gzip.compress((TRACES / "plain.csv").read_bytes() * 50)
    (tmp_path / "cut.csv.gz").write_bytes(whole[: len(whole) // 2])
    with pytest.raises(TraceReadError, match="cannot be read"):
        read_traces(tmp_path / "cut.csv.gz", "csv")


def _fixes(rows):
    return "taxi,time,lon,lat,occupied\n" + "".join(f"{t},{s},{x},{y},{o}\n" for t, s, x, y, o in rows)


def test_taxi_fixes_cut_into_whole_trips_and_pieces(tmp_path):
    lon, lat = -122.41, 37.75
    rows = []
    # taxi a: vacant, 6 occupied fixes a minute apart, vacant again: one whole trip
    rows += [("a", 1000 + 60 * i, lon + 0.001 * i, lat, 0 if i in (0, 7) else 1) for i in range(8)]
    # taxi a again: occupied from the file's first fix of the run (after a 20-minute gap): a piece, then
    # a flag flicker of 2 occupied fixes (too short), vacant
    rows += [("a", 3000 + 60 * i, lon, lat + 0.001 * i, 1) for i in range(5)]
    rows += [("a", 3300, lon, lat, 0), ("a", 3360, lon, lat, 1), ("a", 3420, lon, lat, 1), ("a", 3480, lon, lat, 0)]
    # taxi b, rows out of order: vacant, occupied, then the fixes stop for 10 minutes mid-run (it left the map)
    b = [("b", 500, lon, lat, 0)] + [("b", 560 + 60 * i, lon, lat - 0.001 * i, 1) for i in range(5)]
    b += [("b", 1400 + 60 * i, lon, lat - 0.001 * i, 1) for i in range(5)] + [("b", 1700, lon, lat, 0)]
    rows += b[::-1]
    rows.append(("c", 10, lon, lat, 2))  # a bad flag is reported, the rest reads
    path = tmp_path / "fixes.csv"
    path.write_text(_fixes(rows))
    result = read_traces(path, "cabspotting")
    found = {t.trip: (t.user, t.tags["kind"], t.n_points) for t in result.traces}
    assert found == {
        "a-1060": ("a", "trip", 6),
        "a-3000": ("a", "piece", 5),
        "b-560": ("b", "piece", 5),
        "b-1400": ("b", "piece", 5),
    }
    trip = next(t for t in result.traces if t.trip == "a-1060")
    np.testing.assert_array_equal(trip.points[:, 2], 1060 + 60 * np.arange(6))
    np.testing.assert_allclose(trip.points[:, 0], lon + 0.001 * np.arange(1, 7))
    assert len(result.errors) == 1 and "occupied must be 0 or 1" in result.errors[0].reason
    (tmp_path / "wrong.csv").write_text("taxi,time,lon,lat\n")
    with pytest.raises(TraceReadError, match="occupied"):
        read_traces(tmp_path / "wrong.csv", "cabspotting")


@pytest.mark.shared_data
def test_the_san_francisco_fixes_give_the_shared_trips():
    """The occupied trips cut from every fix in the map's box include nearly all of the shared trip file's
    (which keeps only trips whose every fix lies inside the map), and add the pieces that leave it."""
    fixes = read_traces(require_shared("sf/cabspotting_fixes_2008-05-17_06-02.csv.gz"), "cabspotting")
    trips = read_traces(require_shared("sf/cabspotting_trips_2008-05-17_06-02.csv.gz"), "csv")
    assert not fixes.errors and not trips.errors
    assert len(trips.traces) == 10_850
    whole = {t.trip for t in fixes.traces if t.tags["kind"] == "trip"}
    shared = {t.trip for t in trips.traces}
    assert len(shared & whole) >= 0.95 * len(shared)
    assert sum(t.tags["kind"] == "piece" for t in fixes.traces) > len(whole)
    assert len({t.user for t in fixes.traces}) >= 523
