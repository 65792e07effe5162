"""``procab evaluate``: planted drivers and real trips, its files, its determinism and its errors."""

import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from app.cli import cli
from app.evaluation import EvaluationError, EvaluationTrip, split_trips
from models.timing.scoring import METHODS as DURATION_METHODS
from tests.conftest import require_shared

runner = CliRunner()

SMALL = ["--markov-grids", "1,4", "--baseline-trips", "30"]


def invoke(*args, data_dir):
    return runner.invoke(cli, ["--data-dir", str(data_dir), *args])


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("evaluate")
    made = invoke("network", "synth", "--segments", "900", "--seed", "2", "--name", "city", data_dir=data_dir)
    assert made.exit_code == 0, made.output
    return data_dir


def test_planted_report_has_the_tables_plots_and_oracle_and_reruns_identically(city, tmp_path):
    args = ["evaluate", "--network", "city", "--planted", "maxent", "--groups", "2", "--drivers-per-group", "2"]
    args += ["--trips-per-driver", "28", "--split", "random", "--seed", "5", *SMALL]
    first = invoke(*args, "--out", str(tmp_path / "a"), data_dir=city)
    assert first.exit_code == 0, first.output
    for name in ("report.md", "metrics.json", "destination_error.png", "route_match.png"):
        assert (tmp_path / "a" / name).stat().st_size > 0
    assert (tmp_path / "a" / "destination_error.png").read_bytes()[:4] == b"\x89PNG"
    metrics = json.loads((tmp_path / "a" / "metrics.json").read_text())
    routes = metrics["routes"]
    expected = {"Fastest (free-flow time)", "Shortest (distance)", "Markov-1 (1x1)", "Markov-2 (4x4)"}
    expected |= {"Boltzmann actions", "Max-margin planning", "MaxEnt (population)", "MaxEnt (per user)"}
    assert expected | {"Oracle (true weights)"} <= set(routes)
    for row in routes.values():
        # A trip matched ≥ 90 % adds at least 0.9 to the mean's sum.
        assert 0.0 <= row["matching"] <= 1.0 and 0.9 * row["match_90"] <= row["matching"] + 1e-9
    assert routes["Fastest (free-flow time)"]["log_probability"] is None
    assert routes["MaxEnt (population)"]["log_probability"] < 0
    # The model that generated the trips explains them at least as well as the fitted ones do.
    assert routes["Oracle (true weights)"]["log_probability"] >= routes["MaxEnt (population)"]["log_probability"] - 1.0
    destinations = metrics["destinations"]
    assert {"Markov-1", "Markov-2", "Predestination", "MaxEnt (population)"} <= set(destinations)
    assert len(destinations["Predestination"]["top1_km"]) == 9
    # The trivial answers are rows of every report, with the shares within 0.5 and 1 km.
    trivial = destinations["Current position (trivial)"]
    assert {"Dead reckoning (trivial)"} <= set(destinations)
    # Current position at 90 % of the trip is closer to the end than at 10 %.
    assert trivial["top1_km"][-1] < trivial["top1_km"][0]
    assert trivial["top1_km"] == trivial["expected_km"] == trivial["point_km"]  # a point mass: all errors agree
    assert all(a <= b for a, b in zip(trivial["top1_within_0.5km"], trivial["top1_within_1km"], strict=True))
    # All 4 drivers have ≥ 20 training trips, so the per-user table is there.
    assert "routes_frequent_users" in metrics
    report = (tmp_path / "a" / "report.md").read_text()
    assert "## Table 2" in report and "## Table 3" in report and "| Oracle (true weights) |" in report
    assert "| Current position (trivial) |" in report and "within 1 km" in report
    # A model worse than the best trivial answer at some fraction is marked in bold there.
    current = trivial["top1_km"]
    for name, row in destinations.items():
        if "trivial" not in name and any(v > c for v, c in zip(row["top1_km"], current, strict=True)):
            assert any(line.startswith(f"| {name} |") and "**" in line for line in report.splitlines())
    # The per-driver signal test ran on every driver (each has ≥ 10 training trips and test trips).
    signal = metrics["driver_signal"]
    assert signal["drivers"] == 4 and signal["trips"] == metrics["meta"]["test_trips"]
    candidates = {c["model"]: c for c in signal["candidates"]}
    assert {"population", "own θ, no shrinkage", "own residuals, strength 8"} <= set(candidates)
    for c in signal["candidates"]:
        gain = c["log_likelihood"]
        assert gain["low"] <= gain["per_trip"] <= gain["high"] and gain["wins"] + gain["losses"] <= 4
    assert "## Per-driver signal (4 drivers" in report and ("No per-driver signal" in report) != signal["found"]
    # Drop-off habits: the destination prior with the drivers' own ends at each weight, against everyone's.
    assert [row["trust_trips"] for row in signal["dropoffs"]] == [None, 80.0, 20.0, 5.0, 1.25]
    assert signal["dropoffs"][0]["gain"]["per_trip"] == 0.0
    assert all(row["mean_log_probability"] < 0.0 for row in signal["dropoffs"])
    assert "Drop-off habits" in report
    second = invoke(*args, "--out", str(tmp_path / "b"), data_dir=city)
    assert second.exit_code == 0, second.output
    again = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert again["routes"] == metrics["routes"] and again["destinations"] == metrics["destinations"]
    assert again["driver_signal"] == signal


@pytest.mark.parametrize(
    ("population", "split", "model", "drivers", "trips"),
    [("types", "time", "MaxEnt (types)", 6, 20), ("attributes", "user", "MaxEnt (attributes)", 8, 14)],
)
def test_planted_types_and_attributes_have_their_rows_and_beat_group_shrinkage(
    city, tmp_path, population, split, model, drivers, trips
):
    """``--population types`` plants latent types and hides their labels (every trip's group is
    "default"), ``--population attributes`` drivers whose age and vehicle drive their weights; each adds its
    model's rows (routes and destinations), and that model explains the test trips better than group
    shrinkage — for attributes on drivers it has never seen (split by user)."""
    args = ["evaluate", "--network", "city", "--planted", "maxent", "--population", population, "--groups", "3"]
    args += ["--drivers-per-group", str(drivers), "--trips-per-driver", str(trips), "--split", split, "--seed", "1"]
    args += ["--models", "fastest,maxent,maxent-user", "--out", str(tmp_path), *SMALL]
    result = invoke(*args, data_dir=city)
    assert result.exit_code == 0, result.output
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    routes = metrics["routes"]
    assert model in routes and model in metrics["destinations"]
    assert routes[model]["log_probability"] > routes["MaxEnt (per user)"]["log_probability"] + 0.2, routes
    assert routes[model]["matching"] > routes["MaxEnt (per user)"]["matching"], routes
    assert f"| {model} |" in (tmp_path / "report.md").read_text()
    assert metrics["meta"]["population"] == population


def test_bad_requests_name_the_problem(city, tmp_path):
    base = ["evaluate", "--network", "city", "--out", str(tmp_path)]
    cases = {
        "exactly one of --trips FILE or --planted": ["--planted", "maxent", "--trips", "x.csv"],
        "'day' is not one of": ["--planted", "maxent", "--split", "day"],
        "'wild' is not one of": ["--planted", "wild"],
        "--markov-grids": ["--planted", "maxent", "--markov-grids", "a"],
        "unknown models astrology": ["--planted", "maxent", "--models", "fastest,astrology"],
        "no network named 'nowhere'": ["--planted", "maxent", "--network", "nowhere"],
        "'tribes' is not one of": ["--planted", "maxent", "--population", "tribes"],
        "needs drivers with attributes": ["--planted", "maxent", "--models", "fastest,maxent-attributes"],
    }
    for message, extra in cases.items():
        result = invoke(*base, *extra, data_dir=city)
        assert result.exit_code != 0 and message in str(result.exception), (message, result.exception)
    assert not (tmp_path / "report.md").exists()


def trips(starts, users):
    return [
        EvaluationTrip(f"t{i}", np.array([0, 1]), u, "g", s)
        for i, (s, u) in enumerate(zip(starts, users, strict=False))
    ]


def test_splits_by_time_user_and_random():
    items = trips([50.0, 10.0, 40.0, 30.0, 20.0, 60.0, 0.0, 70.0, 80.0, 90.0], list("aabbccddee"))
    train, test = split_trips(items, "time", 0)
    assert sorted(items[i].start for i in test) == [80.0, 90.0]  # the latest 20 %
    assert max(items[i].start for i in train) < min(items[i].start for i in test)
    train, test = split_trips(items, "user", 3)
    assert not {items[i].user for i in train} & {items[i].user for i in test} and len(test) >= 2
    a = split_trips(items, "random", 7)
    b = split_trips(items, "random", 7)
    assert [x.tolist() for x in a] == [x.tolist() for x in b] and len(a[1]) == 2
    with pytest.raises(EvaluationError, match="start time"):
        split_trips(trips([1.0, np.nan, 2.0, 3.0, 4.0], list("abcde")), "time", 0)
    with pytest.raises(EvaluationError, match="too few"):
        split_trips(items[:3], "random", 0)


@pytest.mark.shared_data
def test_porto_trips_evaluate_end_to_end(tmp_path):
    """Real taxi trips, cut to the first 80 so that CI stays quick: matched, split by time, all models."""
    source = require_shared("porto/trips_2013-07-01.csv")
    osm = require_shared("porto/porto.osm.pbf")
    short = tmp_path / "porto80.csv"
    with source.open(newline="") as handle, short.open("w", newline="") as out:
        reader = csv.DictReader(handle)
        writer = csv.DictWriter(out, fieldnames=reader.fieldnames)
        writer.writeheader()
        for i, row in enumerate(reader):
            if i == 80:
                break
            writer.writerow(row)
    made = invoke("network", "import", str(osm), "--name", "porto", data_dir=tmp_path)
    assert made.exit_code == 0, made.output
    result = invoke(
        "evaluate", "--network", "porto", "--trips", str(short), "--group-by", "CALL_TYPE",
        "--out", str(tmp_path / "r"), "--models", "fastest,markov,maxent-features,predestination", *SMALL,
        "--timezone", "Europe/Lisbon", "--duration-fractions", "0.5", data_dir=tmp_path,
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert metrics["meta"]["matching"]["traces"] == 80 and metrics["meta"]["test_trips"] >= 14
    assert metrics["routes"]["Fastest (free-flow time)"]["matching"] > 0.3
    # (MaxEnt with per-segment residuals is exercised on the synthetic city and the training job; on 62 real
    # trips the features-only fit keeps CI quick.)
    assert metrics["routes"]["MaxEnt (population, features only)"]["turn_accuracy"] > 0.5
    trivial = {"Current position (trivial)", "Dead reckoning (trivial)"}
    maxent = "MaxEnt (population, features only)"
    assert set(metrics["destinations"]) == {"Markov-1", "Markov-2", "Predestination", maxent} | trivial
    # Trip durations from half of each timed test trip: every method scored, procab's interval checked.
    (half,) = metrics["durations"].values()
    assert half["trips"] >= 10 and set(half["rmsle"]) == set(DURATION_METHODS)
    assert all(0.0 < v < 3.0 for v in half["rmsle"].values())
    assert 0.0 <= half["remaining_interval_10_90_coverage"] <= 1.0
    assert metrics["fitted"]["travel_times"]["destinations_from"] == maxent
    assert "Trip duration from part of the trip" in (tmp_path / "r" / "report.md").read_text()
    # The test trips are later than the training trips, and the report says by how much.
    periods = metrics["meta"]["periods"]
    assert periods["gap_s"] >= 0 and periods["train_last"] <= periods["test_first"]
    unknown = invoke(
        "evaluate", "--network", "porto", "--trips", str(short), "--group-by", "COLOUR", "--out", str(tmp_path / "x"),
        data_dir=tmp_path,
    )  # fmt: skip
    assert "no trace has the tag 'COLOUR'" in str(unknown.exception)


@pytest.mark.shared_data
def test_san_francisco_taxis_import_and_evaluate_end_to_end(tmp_path):
    """Real taxi fixes with an occupancy flag, cut to 6 taxis so that CI stays quick: cut into whole trips and
    pieces, imported (pieces marked), and evaluated by time with the per-driver signal test."""
    import gzip

    from sqlalchemy import func, select

    from app.db.engine import make_engine
    from app.db.tables import Trip

    source = require_shared("sf/cabspotting_fixes_2008-05-17_06-02.csv.gz")
    osm = require_shared("sf/sf_mission.osm.gz")
    taxis = {"abboip", "abcoij", "abgibo", "abmuyawm", "abniar", "abnovkak"}
    sliced = tmp_path / "six.csv.gz"
    with gzip.open(source, "rt", newline="") as handle, gzip.open(sliced, "wt", newline="") as out:
        out.write(next(handle))
        out.writelines(line for line in handle if line.split(",", 1)[0] in taxis)
    made = invoke("network", "import", str(osm), "--name", "sf", data_dir=tmp_path)
    assert made.exit_code == 0, made.output
    imported = invoke("trips", "import", str(sliced), "--network", "sf", "--format", "cabspotting", data_dir=tmp_path)
    assert imported.exit_code == 0, imported.output
    assert "pieces " in imported.output
    engine = make_engine(f"sqlite:///{tmp_path / 'procab.db'}")
    with engine.connect() as connection:
        kinds = dict(connection.execute(select(Trip.kind, func.count()).group_by(Trip.kind)).all())
    engine.dispose()
    assert kinds["trip"] >= 100 and kinds["piece"] >= 100
    result = invoke(
        "evaluate", "--network", "sf", "--trips", str(sliced), "--format", "cabspotting", "--out", str(tmp_path / "r"),
        "--models", "fastest,maxent", *SMALL, "--timezone", "America/Los_Angeles", "--duration-fractions", "0.5",
        data_dir=tmp_path,
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())
    routes = metrics["routes"]
    assert routes["MaxEnt (population)"]["matching"] > routes["Fastest (free-flow time)"]["matching"]
    signal = metrics["driver_signal"]
    assert 4 <= signal["drivers"] <= 6 and signal["trips"] >= 30  # the taxis with test trips in the later part
    assert f"## Per-driver signal ({signal['drivers']} drivers" in (tmp_path / "r" / "report.md").read_text()
