"""``procab speeds``: learn travel times from the stored trips, and list the learned models."""

from __future__ import annotations

import json
from typing import Annotated, Any

import typer

from app.catalog import register_current_network
from app.cli.common import Progress, cli, open_database, print_table, settings_of
from app.db import queries
from app.db.engine import transaction
from app.jobs.speeds import build_travel_times

speeds_cli = typer.Typer(no_args_is_help=True, help="Travel times learned from the stored trips.")
cli.add_typer(speeds_cli, name="speeds")


def print_metrics(metrics: dict[str, Any]) -> None:
    typer.echo(
        f"travel times {metrics['id']}: {metrics['trips']:,} trips, {metrics['traversals']:,} traversals of "
        f"{metrics['segments_seen']:,} segments; trip pace log-variance τ² {metrics['trip_pace_tau2']}"
    )
    typer.echo("bands      " + ", ".join(f"{name} {n:,}" for name, n in metrics["bands"].items() if n))
    if metrics.get("held_out_trips"):
        errors = metrics["median_abs_error_s"]
        typer.echo(
            f"held out   {metrics['held_out_trips']} newest trips: median |error| of the time over their whole "
            f"segments {errors['learned']} s learned · {errors['posted']} s posted speeds · "
            f"{errors['posted_x_factor']} s posted × {metrics['posted_factor']} (one factor); "
            f"10–90 % interval covers {metrics['interval_10_90_coverage']:.1%}"
        )


@speeds_cli.command("build")
def speeds_build(
    ctx: typer.Context,
    network: Annotated[str, typer.Option(help="Stored network whose timed trips to learn from.")],
    timezone: Annotated[str, typer.Option(help="IANA time zone of the network's local time (time bands).")] = "UTC",
    workers: Annotated[int | None, typer.Option(min=1, help="Matching processes (default: one per core).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the metrics as JSON.")] = False,
) -> None:
    """Match the stored trips again, time every whole segment they cross, learn speed profiles and duration
    spreads by time band, check them on the newest trips, and activate them for the API."""
    settings = settings_of(ctx)
    factory = open_database(settings)
    with transaction(factory) as session:
        register_current_network(session, settings.data_dir, network)
    show = Progress("travel times")
    try:
        metrics = build_travel_times(
            factory, settings.data_dir, network, timezone=timezone, workers=workers, progress=show
        )
    finally:
        show.close()
    if as_json:
        typer.echo(json.dumps(metrics, indent=2))
    else:
        print_metrics(metrics)


@speeds_cli.command("list")
def speeds_list(ctx: typer.Context, network: Annotated[str, typer.Option(help="Stored network.")]) -> None:
    """The network's learned travel-time models, newest first; * marks the active one."""
    factory = open_database(settings_of(ctx))
    with transaction(factory) as session:
        row = queries.get_network(session, name=network)
        rows = queries.list_travel_times(session, network_id=row.id)
        table = []
        for r in rows:
            errors = r.metrics.get("median_abs_error_s", {})
            table.append(
                [
                    "*" if r.active else "",
                    r.id,
                    f"{r.created_at:%Y-%m-%d %H:%M:%S}",
                    r.timezone,
                    r.metrics.get("trips", 0),
                    f"{errors.get('learned', '–')} / {errors.get('posted', '–')} s",
                ]
            )
    print_table(
        ["active", "id", "created", "timezone", "trips", "held-out median error (learned / posted)"],
        table,
        empty=f"no travel times for {network} (procab speeds build)",
        right=frozenset({"id", "trips"}),
    )
