"""``procab evaluate``: every model against the others on held-out trips, as the seed's tables."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

import typer

from app.cli.common import Progress, Stages, choice, cli, settings_of
from app.evaluation import (
    DEFAULT_MODELS,
    GENERATORS,
    MODELS,
    POPULATIONS,
    SPLITS,
    EvaluationConfig,
    EvaluationTrip,
    evaluate,
    planted_trips,
    trips_from_traces,
    write_report,
)
from app.io.artifacts import load_network
from app.io.traces import FORMATS, KIND_TAG, PIECE, read_traces, summarise_errors
from app.jobs.executors import LocalExecutor
from models.errors import ProcabError
from models.maxent.graph import TurnGraph
from models.timing.bands import time_zone


def _grids(text: str) -> tuple[int, ...]:
    try:
        grids = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise ProcabError(f"--markov-grids must be comma-separated whole numbers, not {text!r}") from None
    if not grids or min(grids) < 1:
        raise ProcabError("--markov-grids needs at least one grid of 1 or more cells a side")
    return grids


def _fractions(text: str) -> tuple[float, ...]:
    try:
        fractions = tuple(float(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise ProcabError(f"--duration-fractions must be comma-separated numbers, not {text!r}") from None
    if not all(0.0 < f < 1.0 for f in fractions):
        raise ProcabError("--duration-fractions must lie strictly between 0 and 1")
    return fractions


def _models(models: str, kind: str) -> tuple[str, ...]:
    """The comma-separated models, with the one a planted population of types or attributes needs."""
    chosen = tuple(part.strip() for part in models.split(",") if part.strip())
    extra = {"types": "maxent-types", "attributes": "maxent-attributes"}.get(kind)
    return (*chosen, extra) if extra is not None and extra not in chosen else chosen


def _gps_trips(
    graph: TurnGraph, trips: Path, fmt: str, group_by: str | None, workers: int | None, stages: Stages
) -> tuple[list[EvaluationTrip], dict[str, Any]]:
    """The whole trips of a GPS file, map-matched, and what the report says of them."""
    stages(f"reading {trips.name} as {fmt}")
    read = read_traces(trips, choice(fmt, Literal["porto", "gpx", "csv", "geojson", "cabspotting"]))
    for line in summarise_errors(read.errors):
        typer.echo(f"skipped    {line}", err=True)
    pieces = [t for t in read.traces if t.tags.get(KIND_TAG) == PIECE]
    if pieces:  # every model is scored on whole trips: a piece has no destination to predict
        typer.echo(f"skipped    {len(pieces):,} pieces of trips that leave the map (whole trips only)", err=True)
        read.traces[:] = [t for t in read.traces if t.tags.get(KIND_TAG) != PIECE]
    matching = Progress("matching")
    try:
        found, stats = trips_from_traces(
            graph.network, read.traces, group_by=group_by, workers=workers, say=stages, on_progress=matching
        )
    finally:
        matching.close()
    return found, {"source": trips.name, "matching": stats, "rejected_rows": len(read.errors)}


@cli.command("evaluate")
def evaluate_command(
    ctx: typer.Context,
    network: Annotated[str, typer.Option(help="Stored network the trips drive on.")],
    out: Annotated[Path, typer.Option(help="Directory for report.md, metrics.json and the plots.")],
    trips: Annotated[Path | None, typer.Option(help="GPS trace file to map-match and evaluate on.")] = None,
    fmt: Annotated[str, typer.Option("--format", help=f"Trace file format: {', '.join(FORMATS)}.")] = "porto",
    group_by: Annotated[
        str | None, typer.Option(help="Trace tag whose most frequent value per driver is the group (e.g. CALL_TYPE).")
    ] = None,
    planted: Annotated[
        str | None,
        typer.Option(help=f"Instead of --trips: simulated drivers with known weights ({', '.join(GENERATORS)})."),
    ] = None,
    population: Annotated[
        str,
        typer.Option(
            help=f"Planted: {', '.join(POPULATIONS)} — demographic groups given to the models, latent types with "
            "their labels hidden (adds maxent-types), or drivers whose attributes drive them (adds maxent-attributes)."
        ),
    ] = "groups",
    groups: Annotated[int, typer.Option(min=1, help="Planted: groups (or types) of drivers.")] = 3,
    drivers_per_group: Annotated[int, typer.Option(min=1, help="Planted: drivers per group.")] = 6,
    trips_per_driver: Annotated[int, typer.Option(min=2, help="Planted: trips per driver.")] = 40,
    split: Annotated[str, typer.Option(help=f"How to split train/test: {', '.join(SPLITS)}.")] = "time",
    seed: Annotated[int, typer.Option(help="Seed of the split, the simulation and every fit.")] = 0,
    test_share: Annotated[float, typer.Option(help="Share of trips tested.")] = 0.2,
    markov_grids: Annotated[
        str, typer.Option(help="Destination grids of the Markov models (cells a side).")
    ] = "1,3,5,10,30",
    baseline_trips: Annotated[
        int, typer.Option(min=1, help="Training trips the Boltzmann and max-margin baselines fit on.")
    ] = 150,
    models: Annotated[
        str, typer.Option(help=f"Comma-separated models to run: {', '.join(MODELS)} (default: all but the last two).")
    ] = ",".join(DEFAULT_MODELS),
    workers: Annotated[int | None, typer.Option(min=1, help="Processes for matching and per-user fits.")] = None,
    timezone: Annotated[
        str, typer.Option(help="IANA time zone of the trips' local time (the travel times' time bands).")
    ] = "UTC",
    duration_fractions: Annotated[
        str, typer.Option(help="Timed trips: shares of each trip's time to predict its total from.")
    ] = "0.25,0.5,0.75",
    signal_min_trips: Annotated[
        int,
        typer.Option(
            min=0,
            help="Per-driver signal test: drivers with at least this many training trips (0: no test). Each "
            "driver's own θ and residuals against the population on their test trips.",
        ),
    ] = 10,
    signal_drivers: Annotated[
        int | None, typer.Option(min=1, help="Per-driver signal test: at most this many drivers, drawn at random.")
    ] = None,
) -> None:
    """Map-match (or simulate) trips, split them, train every model on the training part and score the test
    part: route match, ≥ 90 % share, log-probability, turn accuracy, destination error by trip fraction.
    The same seed gives the same numbers."""
    settings = settings_of(ctx)
    stages = Stages()
    if (trips is None) == (planted is None):
        raise ProcabError("give exactly one of --trips FILE or --planted GENERATOR")
    kind = choice(population, Literal["groups", "types", "attributes"])
    if planted is None and kind != "groups":
        raise ProcabError("--population plants drivers: it goes with --planted")
    config = EvaluationConfig(
        split=choice(split, Literal["time", "user", "random"]), seed=seed, test_share=test_share,
        markov_grids=_grids(markov_grids), baseline_trips=baseline_trips, models=_models(models, kind),
        timezone=time_zone(timezone).key, duration_fractions=_fractions(duration_fractions),
        signal_min_trips=signal_min_trips, signal_drivers=signal_drivers,
    )  # fmt: skip
    artifact = load_network(settings.data_dir, network)
    graph = TurnGraph(artifact.network, artifact.features)
    meta: dict[str, Any] = {
        "network_name": network,
        "command": "procab " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
    }
    truth = None
    if trips is not None:
        evaluation_trips, source = _gps_trips(graph, trips, fmt, group_by, workers, stages)
    else:
        generator = choice(planted or "", Literal["maxent", "noisy_cost"])
        stages(f"simulating {groups * drivers_per_group} drivers × {trips_per_driver} trips ({generator})")
        evaluation_trips, truth = planted_trips(
            graph, generator, seed, groups=groups, users_per_group=drivers_per_group, trips_per_user=trips_per_driver,
            population=kind,
        )  # fmt: skip
        source = {"source": f"planted drivers ({generator} generator, {kind})", "generator": generator}
        source["population"] = kind
    meta |= source
    show = Progress("evaluating")
    try:
        result = evaluate(
            graph, evaluation_trips, config, truth=truth, executor=LocalExecutor(workers), meta=meta, on_progress=show
        )
    finally:
        show.close()
    files = write_report(result, out)
    stages("done")
    for path in files:
        typer.echo(f"wrote      {path}")
