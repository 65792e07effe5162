"""The ``procab`` command line."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import typer
from tqdm import tqdm

from app.demo import run_offline_demo
from app.io.artifacts import list_networks, load_network, read_metadata, save_network, validate_name
from app.io.osm import read_osm
from app.io.traces import read_traces, summarise_errors
from app.io.trip_store import save_trips, trip_record
from app.matching import match_traces
from app.settings import Settings, get_settings
from models.errors import ProcabError
from models.network import DrivingSide, UTurnPolicy
from models.synthetic import synthetic_city

cli = typer.Typer(no_args_is_help=True, add_completion=False, help="procab: learn how people drive.")
network_cli = typer.Typer(no_args_is_help=True, help="Road networks: import, synthesise, inspect.")
cli.add_typer(network_cli, name="network")
trips_cli = typer.Typer(no_args_is_help=True, help="GPS trips: read, map-match, store.")
cli.add_typer(trips_cli, name="trips")


class _Stages:
    """Prints each stage of a long command with the time elapsed, so the user sees progress."""

    def __init__(self) -> None:
        self.started = time.perf_counter()

    def __call__(self, message: str) -> None:
        typer.echo(f"[{time.perf_counter() - self.started:6.1f}s] {message}", err=True)


def _settings(ctx: typer.Context) -> Settings:
    settings = ctx.obj
    assert isinstance(settings, Settings)
    return settings


@cli.callback()
def _root(
    ctx: typer.Context,
    data_dir: Annotated[
        Path | None, typer.Option("--data-dir", help="Data directory (default: $PROCAB_DATA_DIR or ./var).")
    ] = None,
) -> None:
    overrides: dict[str, Any] = {"data_dir": data_dir} if data_dir is not None else {}
    ctx.obj = get_settings(**overrides)


def _print_summary(metadata: dict[str, Any], as_json: bool) -> None:
    if as_json:
        typer.echo(json.dumps(metadata, indent=2))
        return
    lon0, lat0, lon1, lat1 = metadata["bbox"]
    typer.echo(f"network   {metadata['name']}  version {metadata['version']}")
    typer.echo(
        f"counts    {metadata['nodes']:,} nodes · {metadata['segments']:,} segments · "
        f"{metadata['turns']:,} turns · {metadata['km']:,.1f} km"
    )
    typer.echo(f"bbox      lon {lon0:.5f} … {lon1:.5f}, lat {lat0:.5f} … {lat1:.5f}")
    typer.echo(f"driving   {metadata['driving_side']}-hand traffic · one-way share {metadata['oneway_share']:.1%}")
    typer.echo(
        "classes   "
        + ", ".join(f"{name} {km:,.1f} km" for name, km in sorted(metadata["class_km"].items(), key=lambda kv: -kv[1]))
    )
    typer.echo(
        f"features  {len(metadata['feature_names'])} (set v{metadata['feature_set_version']}): "
        + ", ".join(metadata["feature_names"])
    )
    component = (metadata.get("source") or {}).get("component")
    if component:
        typer.echo(
            f"dropped   {component['segments_dropped']:,} segments ({component['km_dropped']:,.1f} km) "
            f"outside the largest strongly connected component of {component['components']:,}"
        )


@network_cli.command("import")
def network_import(
    ctx: typer.Context,
    file: Annotated[Path, typer.Argument(help="OSM file: .osm.pbf, .osm, .osm.gz or .osm.bz2")],
    name: Annotated[str, typer.Option(help="Name to store the network under.")],
    u_turns: Annotated[str, typer.Option(help="U-turns: all, dead_ends or none.")] = "all",
    driving_side: Annotated[str, typer.Option(help="right or left")] = "right",
) -> None:
    """Import an OpenStreetMap extract as a road network with its turn features."""
    settings = _settings(ctx)
    validate_name(name)
    stages = _Stages()
    network, report = read_osm(
        file,
        u_turns=_choice(u_turns, UTurnPolicy),
        driving_side=_choice(driving_side, DrivingSide),
        progress=stages,
    )
    stages("computing turn features and writing the artifact")
    metadata = save_network(settings.data_dir, name, network, source={"kind": "osm", **report.as_dict()})
    stages("done")
    _print_summary(metadata, as_json=False)


@network_cli.command("synth")
def network_synth(
    ctx: typer.Context,
    name: Annotated[str, typer.Option(help="Name to store the network under.")],
    segments: Annotated[int, typer.Option(min=100, help="Approximate number of directed segments.")] = 4000,
    seed: Annotated[int, typer.Option(help="Random seed; the same seed gives the same city.")] = 0,
    lon: Annotated[float, typer.Option(min=-180, max=180, help="Centre longitude.")] = -8.611,
    lat: Annotated[float, typer.Option(min=-80, max=80, help="Centre latitude.")] = 41.1496,
) -> None:
    """Generate a seeded synthetic city (grid, arterials, ring motorway) and store it."""
    settings = _settings(ctx)
    validate_name(name)
    _synthesise(settings, name, segments, seed, (lon, lat), _Stages())
    _print_summary(read_metadata(settings.data_dir, name), as_json=False)


def _synthesise(
    settings: Settings, name: str, segments: int, seed: int, centre: tuple[float, float], stages: _Stages
) -> dict[str, Any]:
    stages(f"drawing a synthetic city of about {segments:,} segments (seed {seed})")
    network, layout = synthetic_city(segments, np.random.default_rng(seed), centre=centre)
    stages("computing turn features and writing the artifact")
    source = {
        "kind": "synthetic",
        "seed": seed,
        "requested_segments": segments,
        "centre": list(centre),
        "grid_size": layout.grid_size,
        "component": vars(layout.component),
    }
    metadata = save_network(settings.data_dir, name, network, source=source)
    stages("done")
    return metadata


@network_cli.command("info")
def network_info(
    ctx: typer.Context,
    name: Annotated[str, typer.Argument(help="Stored network name.")],
    version: Annotated[str | None, typer.Option(help="A specific version (default: current).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the metadata as JSON.")] = False,
    verify: Annotated[bool, typer.Option(help="Load the arrays and check the content hash.")] = False,
) -> None:
    """Show counts, bounding box and class mix of a stored network."""
    settings = _settings(ctx)
    if verify:
        artifact = load_network(settings.data_dir, name, version)
        metadata = artifact.metadata
    else:
        metadata = read_metadata(settings.data_dir, name, version)
    _print_summary(metadata, as_json)
    if verify and not as_json:
        typer.echo(f"verified  content hash matches ({metadata['version']})")


@network_cli.command("list")
def network_list(ctx: typer.Context) -> None:
    """List stored networks."""
    settings = _settings(ctx)
    names = list_networks(settings.data_dir)
    if not names:
        typer.echo(f"no networks in {settings.data_dir}")
    for name in names:
        metadata = read_metadata(settings.data_dir, name)
        typer.echo(f"{name}\t{metadata['version']}\t{metadata['segments']:,} segments\t{metadata['turns']:,} turns")


@trips_cli.command("import")
def trips_import(
    ctx: typer.Context,
    file: Annotated[Path, typer.Argument(help="Trace file.")],
    network: Annotated[str, typer.Option(help="Stored network to match onto.")],
    fmt: Annotated[str, typer.Option("--format", help="porto, gpx, csv or geojson.")] = "porto",
    user: Annotated[str | None, typer.Option(help="User id for formats that carry none.")] = None,
    name: Annotated[str | None, typer.Option(help="Name of the stored trip set (default: the file's stem).")] = None,
    workers: Annotated[int | None, typer.Option(min=1, help="Matching processes (default: one per core).")] = None,
) -> None:
    """Read GPS traces, map-match them onto a network and store the matched trips."""
    settings = _settings(ctx)
    stages = _Stages()
    artifact = load_network(settings.data_dir, network)
    stages(f"reading {file.name} as {fmt}")
    result = read_traces(file, _choice(fmt, Literal["porto", "gpx", "csv", "geojson"]), user)
    stages(f"matching {len(result.traces):,} traces onto {network} ({artifact.network.n_segments:,} segments)")
    records, unmatched, whole, points = [], 0, 0, 0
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
        whole += matched.breaks == 0
        records.append(trip_record(trace, matched, artifact.network.version))
    elapsed = max(time.perf_counter() - started, 1e-9)
    target = save_trips(settings.data_dir, network, name or validate_name(file.name.split(".")[0]), records)
    stages("done")
    typer.echo(
        f"read       {len(result.traces) + len(result.errors):,} trips: {len(result.traces):,} readable, "
        f"{len(result.errors):,} rejected"
    )
    typer.echo(f"matched    {len(records):,} trips ({whole:,} without a break), {unmatched:,} entirely off the map")
    typer.echo(f"speed      {points:,} points in {elapsed:.1f} s = {points / elapsed:,.0f} points/s")
    for line in summarise_errors(result.errors):
        typer.echo(f"rejected   {line}")
    typer.echo(f"stored     {target}")


@cli.command("demo")
def demo(ctx: typer.Context) -> None:
    """Build the embedded demo: a synthetic city, simulated drivers, learned weights and predictions."""
    settings = _settings(ctx)
    stages = _Stages()
    metadata = _synthesise(
        settings, settings.demo_network, settings.demo_segments, settings.demo_seed, (-8.611, 41.1496), stages
    )
    _print_summary(metadata, as_json=False)
    network = load_network(settings.data_dir, settings.demo_network).network
    result = run_offline_demo(network, settings.demo_seed, stages)
    stages("done")
    typer.echo("")
    typer.echo(f"learned    from {result.trips} simulated trips of {result.users} drivers in 2 groups")
    typer.echo(
        f"recovery   cosine(population θ, planted) = {result.population_cosine:.3f}; "
        f"median per-driver cosine {result.user_cosine_median:.3f} (shrinkage {result.user_strength:g} trips)"
    )
    typer.echo(
        f"new trip   personalised MAP route covers {result.map_route_match:.0%} of the true route "
        f"(fastest route: {result.fastest_route_match:.0%})"
    )
    typer.echo(
        f"halfway    true destination {'is' if result.destination_found else 'is not'} in the top-3 predicted places"
    )
    typer.echo("")
    typer.echo(f"The demo network is stored under {settings.data_dir / 'networks' / settings.demo_network}.")
    typer.echo(f"Inspect it with: .venv/bin/procab --data-dir {settings.data_dir} network info {settings.demo_network}")
    typer.echo("The database, training jobs and the HTTP API arrive with their issues; then this serves the demo.")


def _choice(value: str, allowed: Any) -> Any:
    options = allowed.__args__
    if value not in options:
        raise ProcabError(f"{value!r} is not one of: {', '.join(options)}")
    return value


def main() -> None:
    """Console entry point: domain errors become a one-line message and exit status 2."""
    try:
        cli(standalone_mode=False)
    except ProcabError as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except typer.Abort:
        sys.exit(1)
    except Exception as exc:  # click's usage errors
        import click

        if isinstance(exc, click.ClickException):
            exc.show()
            sys.exit(exc.exit_code)
        raise
