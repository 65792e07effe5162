import json
import os
import re
import subprocess
import sys

import numpy as np
from typer.testing import CliRunner

from app.cli import cli

#: the procab command as the console script runs it
PROCAB = [sys.executable, "-c", "from app.cli import main; main()"]

runner = CliRunner()


def invoke(*args, data_dir):
    return runner.invoke(cli, ["--data-dir", str(data_dir), *args])


def test_synth_then_info_and_list(tmp_path):
    result = invoke("network", "synth", "--segments", "600", "--seed", "3", "--name", "small", data_dir=tmp_path)
    assert result.exit_code == 0, result.output
    assert "segments" in result.output and "version" in result.output
    info = invoke("network", "info", "small", "--json", data_dir=tmp_path)
    assert info.exit_code == 0, info.output
    metadata = json.loads(info.stdout)
    assert metadata["name"] == "small" and metadata["source"]["seed"] == 3
    assert 500 < metadata["segments"] < 700
    listing = invoke("network", "list", data_dir=tmp_path).output.splitlines()
    assert listing[0].split() == ["name", "version", "segments", "turns"] and listing[1].startswith("small ")
    verified = invoke("network", "info", "small", "--verify", data_dir=tmp_path)
    assert verified.exit_code == 0 and "content hash matches" in verified.output


def test_import_keeps_the_components_asked_for(tmp_path, osm_fixture):
    osm = str(osm_fixture("crossroads.osm"))
    kept = invoke("network", "import", osm, "--name", "every", "--keep-components", "all", data_dir=tmp_path)
    assert kept.exit_code == 0, kept.output
    assert "kept      every road" in kept.output
    assert (
        json.loads(invoke("network", "info", "every", "--json", data_dir=tmp_path).stdout)["source"]["component"][
            "kept"
        ]
        == "all"
    )
    wrong = invoke("network", "import", osm, "--name", "x", "--keep-components", "most", data_dir=tmp_path)
    assert wrong.exit_code != 0 and "'most' is not one of: strong, weak, all" in str(wrong.exception)


def test_an_imported_network_is_served_at_once(tmp_path, osm_fixture):
    """`network import` registers the network: the API matches on it before any trip was imported."""
    from fastapi.testclient import TestClient

    from app.api import create_app
    from app.io.artifacts import load_network
    from app.settings import get_settings

    result = invoke("network", "import", str(osm_fixture("crossroads.osm")), "--name", "cross", data_dir=tmp_path)
    assert result.exit_code == 0, result.output
    assert "registered cross" in result.output
    network = load_network(tmp_path, "cross").network
    line = network.geometry(int(np.argmax(network.length_m)))
    points = [[float(x), float(y), 10.0 * i] for i, (x, y) in enumerate(line)]
    settings = get_settings(data_dir=tmp_path, require_auth=False, embedded_worker=False)
    with TestClient(create_app(settings)) as client:
        response = client.post("/v1/match", json={"network": "cross", "points": points})
    assert response.status_code == 200, response.text
    assert response.json()["segments"]


def test_import_osm_reports_counts_and_class_mix(tmp_path, osm_fixture):
    result = invoke("network", "import", str(osm_fixture("crossroads.osm")), "--name", "cross", data_dir=tmp_path)
    assert result.exit_code == 0, result.output
    assert "secondary" in result.output and "turns" in result.output


def run_procab(*args):
    """The real console entry point, as a user runs it."""
    return subprocess.run(
        [sys.executable, "-c", "from app.cli import main; main()", *args], capture_output=True, text=True
    )


def test_errors_exit_with_a_message(tmp_path):
    missing = run_procab("--data-dir", str(tmp_path), "network", "info", "nope")
    assert missing.returncode == 2
    assert "no network named 'nope'" in missing.stderr
    bad = run_procab("--data-dir", str(tmp_path), "network", "import", "/nonexistent.osm", "--name", "x")
    assert bad.returncode == 2 and "no such file" in bad.stderr
    policy = run_procab(
        "--data-dir", str(tmp_path), "network", "import", "/nonexistent.osm", "--name", "x", "--u-turns", "sometimes"
    )
    assert policy.returncode == 2 and "'sometimes' is not one of" in policy.stderr


def test_demo_builds_stores_trains_and_predicts(tmp_path):
    from sqlalchemy import create_engine, func, select

    from app.db.tables import ActiveWeights, TrainingJob, Trip

    result = invoke("demo", data_dir=tmp_path)
    assert result.exit_code == 0, result.output
    assert (tmp_path / "networks" / "demo" / "CURRENT").is_file()
    assert "9 rows active: population, 2 groups, 6 users" in result.output
    assert "cosine(population θ, planted)" in result.output
    # What the demo is for: personalised routes clearly beat fastest, the destination narrows.
    routes = re.search(
        r"personalised route covers (\d+)% of the driven one, fastest (\d+)%, shortest (\d+)%", result.output
    )
    assert routes, result.output
    personal, fastest, shortest = (int(v) for v in routes.groups())
    assert personal >= fastest + 15 and personal >= shortest + 15
    narrowing = re.search(
        r"P\(within 300 m of where the trip ends\): (\d+)% .* → (\d+)% at three quarters", result.output
    )
    assert narrowing and int(narrowing.group(2)) >= 2 * int(narrowing.group(1)), result.output
    engine = create_engine(f"sqlite:///{tmp_path / 'procab.db'}")
    with engine.connect() as connection:
        assert connection.scalar(select(func.count()).select_from(Trip)) == 150
        assert connection.scalar(select(func.count()).select_from(ActiveWeights)) == 9
        assert connection.scalar(select(TrainingJob.status)) == "succeeded"
    engine.dispose()
    assert "http://127.0.0.1:8000/map#key=pk_" in result.output
    # rerunning is safe: no duplicate trips, a new training; the addresses name the port it will serve on
    again = invoke("demo", "--port", "8101", data_dir=tmp_path)
    assert again.exit_code == 0, again.output
    assert "job 2 on" in again.output
    assert "http://127.0.0.1:8101/map#key=pk_" in again.output and ":8000" not in again.output
    # ... and prints the same keys, which still work; without the keys file, new ones and the old revoked.
    keys = re.compile(r"(?:client key for \S+|admin key:)\s+(pk_\S+)")
    first, second = keys.findall(result.output), keys.findall(again.output)
    assert len(first) == 2 and first == second and "as before" in again.output
    (tmp_path / "demo-keys.json").unlink()
    third = invoke("demo", data_dir=tmp_path)
    new = keys.findall(third.output)
    assert len(new) == 2 and not set(new) & set(first) and "earlier demo keys revoked" in third.output
    from app.auth import digest_of
    from app.db.tables import ApiKey

    engine = create_engine(f"sqlite:///{tmp_path / 'procab.db'}")
    with engine.connect() as connection:
        live = connection.execute(select(ApiKey.digest).where(ApiKey.revoked_at.is_(None))).scalars().all()
    engine.dispose()
    assert sorted(live) == sorted(digest_of(key) for key in new)


def test_trips_import_matches_and_stores(tmp_path):
    from sqlalchemy import create_engine, select
    from sqlalchemy.orm import Session

    from app.db.tables import Trip, User
    from tests.conftest import require_shared

    osm = require_shared("gpx/issue-70.osm.gz")
    gpx = require_shared("gpx/issue-70.gpx")
    assert invoke("network", "import", str(osm), "--name", "novisad", data_dir=tmp_path).exit_code == 0
    result = invoke(
        "trips", "import", str(gpx), "--network", "novisad", "--format", "gpx", "--user", "ana", data_dir=tmp_path
    )
    assert result.exit_code == 0, result.output
    assert "matched    1 trips (1 without a break)" in result.output
    assert "stored     1 new trips in the database (0 were already there)" in result.output
    engine = create_engine(f"sqlite:///{tmp_path / 'procab.db'}")
    with Session(engine) as session:
        trip, user = session.execute(select(Trip, User.external_id).join(User, User.id == Trip.user_id)).one()
    engine.dispose()
    assert user == "ana" and len(trip.points) == 17 and len(trip.segment_path) > 3 and trip.matched_share == 1.0
    again = invoke(
        "trips", "import", str(gpx), "--network", "novisad", "--format", "gpx", "--user", "ana", data_dir=tmp_path
    )
    assert "stored     0 new trips in the database (1 were already there)" in again.output


def test_trips_import_reports_rejected_rows(tmp_path):
    from tests.conftest import FIXTURES

    assert (
        invoke("network", "synth", "--segments", "800", "--seed", "1", "--name", "town", data_dir=tmp_path).exit_code
        == 0
    )
    result = invoke(
        "trips",
        "import",
        str(FIXTURES / "traces" / "plain.csv"),
        "--network",
        "town",
        "--format",
        "csv",
        data_dir=tmp_path,
    )
    assert result.exit_code == 0, result.output
    assert "3 trips: 1 readable, 2 rejected" in result.output
    assert "times decrease" in result.output


def test_users_train_jobs_and_weights_commands(tmp_path, monkeypatch):
    """The offline loop from the command line: demographics, a training job, listing, rollback."""
    monkeypatch.setenv("PROCAB_DEMO_SEGMENTS", "1500")
    assert invoke("demo", data_dir=tmp_path).exit_code == 0
    users = tmp_path / "users.csv"
    users.write_text("user_id,age,sex\ndriver-g0-u0,30-39,f\ndriver-g0-u1,30-39,m\nnewcomer,60+,f\n")
    imported = invoke("users", "import", str(users), "--group-by", "age", data_dir=tmp_path)
    assert imported.exit_code == 0, imported.output
    assert "1 created, 2 updated; 2 groups: 30-39, 60+" in imported.output
    bad = tmp_path / "bad.csv"
    bad.write_text("id,age\nx,1\n")
    refused = run_procab("--data-dir", str(tmp_path), "users", "import", str(bad))
    assert refused.returncode == 2 and "needs a user_id column" in refused.stderr
    trained = invoke("train", "--network", "demo", "--max-iter", "30", data_dir=tmp_path)
    assert trained.exit_code == 0, trained.output
    assert "succeeded on local" in trained.output and "groups" in trained.output
    jobs = invoke("jobs", "list", data_dir=tmp_path).output.splitlines()
    assert jobs[0].split()[:3] == ["id", "status", "progress"]  # a table under its headers
    assert jobs[1].split()[:2] == ["2", "succeeded"]
    shown = json.loads(invoke("jobs", "show", "2", data_dir=tmp_path).stdout)
    # Groups with trips: 30-39 (two regrouped drivers), g0 (its third driver) and g1; 60+ has no trips yet.
    assert shown["status"] == "succeeded" and shown["result"]["groups"] == 3
    listing = invoke("weights", "list", "--network", "demo", data_dir=tmp_path).output.splitlines()
    assert listing[0].split()[:3] == ["active", "id", "scope"]
    first_population = [line for line in listing if " population " in line][-1]
    weights_id = first_population.split()[0]
    assert not first_population.startswith("*")  # the newer training's row is active
    rolled = invoke("weights", "activate", weights_id, data_dir=tmp_path)
    assert rolled.exit_code == 0 and f"weights {weights_id} for population" in rolled.output
    listing = invoke("weights", "list", "--network", "demo", data_dir=tmp_path).output.splitlines()
    assert any(line.split()[:2] == ["*", weights_id] for line in listing)
    queued = invoke("train", "--network", "demo", "--queue", data_dir=tmp_path)
    assert "queued job 3" in queued.output
    worker = invoke("worker", "--once", data_dir=tmp_path)
    assert worker.exit_code == 0 and "worker ran 1 jobs" in worker.output


def test_the_worker_lowers_its_cpu_priority_as_set(tmp_path, monkeypatch):
    """``procab worker`` (and the fits it starts) runs ``worker_nice`` below the API; 0 leaves it alone."""
    import os

    calls: list[int] = []
    monkeypatch.setattr(os, "nice", lambda n: calls.append(n) or n)
    monkeypatch.delenv("PROCAB_WORKER_NICE")
    assert invoke("worker", "--once", data_dir=tmp_path).exit_code == 0
    assert calls == [10]
    monkeypatch.setenv("PROCAB_WORKER_NICE", "0")
    assert invoke("worker", "--once", data_dir=tmp_path).exit_code == 0
    assert calls == [10]
    monkeypatch.setenv("PROCAB_WORKER_NICE", "25")
    refused = invoke("worker", "--once", data_dir=tmp_path)
    assert refused.exit_code == 2 and "worker_nice" in refused.output.lower(), refused.output
    assert calls == [10]


def test_usage_mistakes_print_one_error_line_and_exit_2(tmp_path):
    from tests.conftest import REPO

    for args, says in (
        (["no-such-command"], "No such command 'no-such-command'"),
        (["evaluate"], "Missing option '--network'"),
        (["network", "synth", "--segments", "lots"], "Invalid value for '--segments'"),
        (["keys", "create", "--role", "superuser"], "role must be admin or client"),
        (["users", "delete", "nobody"], "user nobody does not exist"),
        (["trips", "purge"], "say how old"),
        (["train", "--network", "demo", "--types", "lots"], "--types takes a whole number or 'auto'"),
        # a database that is down: one line, not the driver's traceback
        (["--database", "postgresql+psycopg://nobody@127.0.0.1:1/x", "jobs", "list"], "cannot use the database"),
    ):
        done = subprocess.run(
            [sys.executable, "-c", "from app.cli import main; main()", "--data-dir", str(tmp_path), *args],
            cwd=REPO, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert done.returncode == 2, (args, done.stderr)
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and says in lines[0], done.stderr
        assert "Traceback" not in done.stdout + done.stderr


def test_serve_on_a_taken_port_fails_in_one_line_before_starting(tmp_path):
    import socket

    from tests.conftest import REPO

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        done = subprocess.run(
            [sys.executable, "-c", "from app.cli import main; main()", "--data-dir", str(tmp_path), "serve",
             "--port", str(port)],
            cwd=REPO, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines() == [
        f"error: cannot listen on 127.0.0.1:{port}: Address already in use (another server listens there: stop it "
        "or pick another --port)"
    ]
    assert "startup complete" not in done.stdout + done.stderr and not (tmp_path / "procab.db").exists()


def test_progress_prints_one_line_per_stage_and_counted_stages_with_an_eta(monkeypatch, capsys) -> None:
    """Without a terminal: a line when a stage starts, iterations and counts at most every ``every_s`` (the
    counts with a rate and an ETA), and a closing line with the stage's time."""
    from app.cli import common

    clock = [100.0]
    monkeypatch.setattr(common.time, "perf_counter", lambda: clock[0])
    monkeypatch.setattr(common.sys.stderr, "isatty", lambda: False, raising=False)
    show = common.Progress("training", every_s=10.0)
    messages = ["population: θ without residuals"]
    messages += [f"population: θ without residuals: iteration {i}, objective -{30 - i}.000" for i in range(1, 8)]
    messages += ["users: fitting 100 users"] + [f"users: fitting 100 users ({i}/100 fits)" for i in range(1, 101)]
    for message in messages:
        clock[0] += 1.0
        show(0.5, message)
    lines = [line for line in capsys.readouterr().err.splitlines() if line]
    assert lines[0].endswith("population: θ without residuals")
    iterations = [line for line in lines if "iteration" in line]
    assert len(iterations) == 0  # 7 s of iterations: under the 10 s between lines
    counted = [line for line in lines if "users" in line]
    assert counted[0].endswith("users: fitting 100 users")
    assert counted[-1].endswith("(100/100 fits in 100.0 s)")
    middle = counted[1:-1]
    assert 8 <= len(middle) <= 10  # one per 10 s of a 100 s stage
    assert "1.0/s, ETA" in middle[0]
    eta = int(middle[0].rsplit("ETA ", 1)[1].split()[0])
    done = int(middle[0].split("(", 1)[1].split("/", 1)[0])
    assert eta == 100 - done  # one fit per second left to do
    assert len(lines) == 1 + len(counted)


def _commands():
    """(command path, command) of every procab command, groups included."""
    from typer.main import get_command

    from app.cli import cli

    def walk(command, path):
        yield path, command
        for name, sub in getattr(command, "commands", {}).items():  # a group (typer's own class in this version)
            yield from walk(sub, (*path, name))

    return [(" ".join(path), command) for path, command in walk(get_command(cli), ("procab",))]


def test_every_command_says_what_it_does_in_its_help():
    found = _commands()
    assert len([c for _, c in found if not hasattr(c, "commands")]) >= 20
    assert [name for name, c in found if not (c.help or "").strip()] == []
    # Every option and argument is explained in a sentence: capitalised, without Markdown backticks (the
    # help shows them literally).
    texts = [(f"{name} {p.name}", (getattr(p, "help", None) or "").strip()) for name, c in found for p in c.params]
    texts += [(name, (c.help or "").strip()) for name, c in found]
    assert [where for where, text in texts if not text and not where.endswith(" help")] == []
    assert [where for where, text in texts if "`" in text] == []
    assert [where for where, text in texts if text and not text[0].isupper()] == []


def test_help_shows_no_value_for_a_flag_and_usage_errors_point_to_the_subcommand(tmp_path):
    env = {**os.environ, "COLUMNS": "120", "PROCAB_DATA_DIR": str(tmp_path)}
    shown = subprocess.run([*PROCAB, "train", "--help"], capture_output=True, text=True, env=env, check=True).stdout
    queue = next(line for line in shown.splitlines() if "--queue" in line)
    assert "<bool>" not in queue and "<bool>" not in shown
    assert "<str>" in next(line for line in shown.splitlines() if "--network" in line)  # options with values do
    missing = subprocess.run([*PROCAB, "train"], capture_output=True, text=True, env=env)
    assert missing.returncode == 2 and missing.stderr.strip().splitlines() == [
        "error: Missing option '--network'. (see procab train --help)"
    ]
    typo = subprocess.run([*PROCAB, "trips", "import", "--bogus"], capture_output=True, text=True, env=env)
    assert typo.returncode == 2 and "(see procab trips import --help)" in typo.stderr
    bare = subprocess.run([*PROCAB, "trips"], capture_output=True, text=True, env=env)
    assert bare.returncode == 2 and "import" in bare.stdout + bare.stderr and "error:" not in bare.stderr
