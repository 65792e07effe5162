"""``procab trips``: read GPS traces, map-match them, store the matched trips in the database."""

from __future__ import annotations

import time
from datetime import timedelta
from pathlib import Path
from typing import Annotated, Literal

import typer
from tqdm import tqdm

from app.catalog import register_current_network
from app.cli.common import Stages, choice, cli, open_database, settings_of
from app.db import queries
from app.db.engine import transaction
from app.io.artifacts import load_network
from app.io.traces import FORMATS, KIND_TAG, PIECE, TRIP, read_traces, summarise_errors
from app.matching import match_traces, trips_to_store
from models.errors import ProcabError

trips_cli = typer.Typer(no_args_is_help=True, help="GPS trips: read, map-match, store.")
cli.add_typer(trips_cli, name="trips")


@trips_cli.command("import")
def trips_import(
    ctx: typer.Context,
    file: Annotated[Path, typer.Argument(help="Trace file.")],
    network: Annotated[str, typer.Option(help="Stored network to match onto.")],
    fmt: Annotated[
        str,
        typer.Option(
            "--format",
            help=f"Trace file format: {', '.join(FORMATS)} (plain, .gz or .bz2); cabspotting: taxi fixes with an "
            "occupancy flag, "
            "cut into occupied trips and pieces that leave the map.",
        ),
    ] = "porto",
    user: Annotated[str | None, typer.Option(help="User id for formats that carry none.")] = None,
    workers: Annotated[int | None, typer.Option(min=1, help="Matching processes (default: one per core).")] = None,
) -> None:
    """Read GPS traces, map-match them onto a network and store the matched trips (rerunning is safe:
    trips already stored are skipped)."""
    settings = settings_of(ctx)
    stages = Stages()
    factory = open_database(settings)
    artifact = load_network(settings.data_dir, network)
    stages(f"reading {file.name} as {fmt}")
    result = read_traces(file, choice(fmt, Literal["porto", "gpx", "csv", "geojson", "cabspotting"]), user)
    stages(f"matching {len(result.traces):,} traces onto {network} ({artifact.network.n_segments:,} segments)")
    new_trips: list[queries.NewTrip] = []
    unmatched, unowned, whole, points, matched_traces, broken_off = 0, 0, 0, 0, 0, 0
    started = time.perf_counter()
    matches = tqdm(
        match_traces(artifact.network, result.traces, workers=workers),
        total=len(result.traces),
        unit="trip",
        disable=None,
    )
    for trace, matched in zip(result.traces, matches, strict=True):
        points += trace.n_points
        if not matched.pieces:
            unmatched += 1
            continue
        if trace.user is None:
            unowned += 1
            continue
        whole += matched.breaks == 0
        kind = PIECE if trace.tags.get(KIND_TAG) == PIECE else TRIP
        stored = trips_to_store(trace, matched, user=trace.user, external_id=trace.trip, source=fmt, kind=kind)
        matched_traces += bool(stored)
        broken_off += max(len(stored) - 1, 0)
        new_trips.extend(stored)
    elapsed = max(time.perf_counter() - started, 1e-9)
    stages("storing")
    with transaction(factory) as session:
        row = register_current_network(session, settings.data_dir, network)
        added, present = queries.add_trips(session, network=row, trips=new_trips)
    stages("done")
    typer.echo(
        f"read       {len(result.traces) + len(result.errors):,} trips: {len(result.traces):,} readable, "
        f"{len(result.errors):,} rejected"
    )
    typer.echo(f"matched    {matched_traces:,} trips ({whole:,} without a break), {unmatched:,} entirely off the map")
    pieces = sum(t.kind == PIECE for t in new_trips) - broken_off
    if broken_off:
        typer.echo(f"broken     {broken_off:,} more pieces where traces break (stored for route learning only)")
    if pieces:
        typer.echo(f"pieces     {pieces:,} of them leave the map (stored for route learning, not as destinations)")
    if unowned:
        typer.echo(f"skipped    {unowned:,} trips without a user (give --user)")
    typer.echo(f"speed      {points:,} points in {elapsed:.1f} s = {points / elapsed:,.0f} points/s")
    for line in summarise_errors(result.errors):
        typer.echo(f"rejected   {line}")
    typer.echo(f"stored     {added:,} new trips in the database ({present:,} were already there)")


@trips_cli.command("purge")
def trips_purge(
    ctx: typer.Context,
    older_than_days: Annotated[
        float | None,
        typer.Option(min=0.0, help="Age in days (default: the PROCAB_RAW_POINTS_RETENTION_DAYS setting)."),
    ] = None,
) -> None:
    """Drop the raw GPS points of trips that ended longer ago (matched segment paths stay for training)."""
    settings = settings_of(ctx)
    days = older_than_days if older_than_days is not None else settings.raw_points_retention_days
    if days is None:
        raise ProcabError("say how old: --older-than-days N, or set PROCAB_RAW_POINTS_RETENTION_DAYS")
    factory = open_database(settings)
    with transaction(factory) as session:
        purged = queries.purge_raw_points(session, older_than=timedelta(days=days))
    typer.echo(f"purged     points of {purged['trips']:,} stored trips and {purged['live_points']:,} live points")
