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
    broken = tmp_path / "broken.gpx"
    broken.write_text("<gpx><trk>")
    with pytest.raises(TraceReadError, match="GPX"):
        read_traces(broken, "gpx")
    with pytest.raises(TraceReadError, match="unknown trace format"):
        read_traces(broken, "kml")
    wrong = tmp_path / "wrong.csv"
    wrong.write_text("a,b\n1,2\n")
    with pytest.raises(TraceReadError, match="lon, lat, time"):
        read_traces(wrong, "csv")
    with pytest.raises(TraceReadError, match="Porto"):
        read_traces(wrong, "porto")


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
