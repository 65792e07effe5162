"""``procab network``: import, synthesise and inspect road networks."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from app.catalog import register_current_network
from app.cli.common import Stages, choice, cli, open_database, print_table, settings_of
from app.db.engine import transaction
from app.io.artifacts import list_networks, load_network, read_metadata, save_network, validate_name
from app.io.osm import read_osm
from app.settings import Settings
from models.network.roads import Components, DrivingSide, UTurnPolicy
from models.network.synthetic import synthetic_city

network_cli = typer.Typer(no_args_is_help=True, help="Road networks: import, synthesise, inspect.")
cli.add_typer(network_cli, name="network")


def print_summary(metadata: dict[str, Any], as_json: bool) -> None:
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
        kept = component.get("kept", "strong")
        part = {"strong": "strongly connected component", "weak": "weakly connected component"}.get(kept)
        if part is None:
            typer.echo(f"kept      every road ({component['components']:,} strongly connected components)")
        else:
            typer.echo(
                f"dropped   {component['segments_dropped']:,} segments ({component['km_dropped']:,.1f} km) "
                f"outside the largest {part} of {component['components']:,}"
            )


def register(settings: Settings, name: str, factory: Any) -> None:
    """Register the network's current version in the database, so the API serves it at once."""
    with transaction(factory) as session:
        row = register_current_network(session, settings.data_dir, name)
        row_id, version = row.id, row.version
    typer.echo(f"registered {name} {version} in the database (network {row_id}): the API serves it now")


@network_cli.command("import")
def network_import(
    ctx: typer.Context,
    file: Annotated[Path, typer.Argument(help="OSM file: .osm.pbf, .osm, .osm.gz or .osm.bz2.")],
    name: Annotated[str, typer.Option(help="Name to store the network under.")],
    u_turns: Annotated[str, typer.Option(help="U-turns: all, dead_ends or none.")] = "all",
    driving_side: Annotated[
        str, typer.Option(help="Which side of the road traffic drives on: right or left.")
    ] = "right",
    keep_components: Annotated[
        str,
        typer.Option(
            help="Which roads to keep. strong: the largest strongly connected part (routes between any two "
            "segments); weak: the "
            "largest weakly connected one (also roads that only lead out or in, e.g. one-way roads cut at the "
            "extract's edge); all: every road."
        ),
    ] = "strong",
) -> None:
    """Import an OpenStreetMap extract as a road network with its turn features, and register it in the
    database."""
    settings = settings_of(ctx)
    validate_name(name)
    factory = open_database(settings)  # before the long part: a database that is not ready fails at once
    stages = Stages()
    network, report = read_osm(
        file,
        u_turns=choice(u_turns, UTurnPolicy),
        driving_side=choice(driving_side, DrivingSide),
        components=choice(keep_components, Components),
        progress=stages,
    )
    stages("computing turn features and writing the artifact")
    metadata = save_network(settings.data_dir, name, network, source={"kind": "osm", **report.as_dict()})
    stages("done")
    print_summary(metadata, as_json=False)
    register(settings, name, factory)


@network_cli.command("synth")
def network_synth(
    ctx: typer.Context,
    name: Annotated[str, typer.Option(help="Name to store the network under.")],
    segments: Annotated[int, typer.Option(min=100, help="Approximate number of directed segments.")] = 4000,
    seed: Annotated[int, typer.Option(help="Random seed; the same seed gives the same city.")] = 0,
    lon: Annotated[float, typer.Option(min=-180, max=180, help="Centre longitude.")] = -8.611,
    lat: Annotated[float, typer.Option(min=-80, max=80, help="Centre latitude.")] = 41.1496,
) -> None:
    """Generate a seeded synthetic city (grid, arterials, ring motorway), store it and register it in the
    database."""
    settings = settings_of(ctx)
    validate_name(name)
    factory = open_database(settings)
    synthesise(settings, name, segments, seed, (lon, lat), Stages())
    print_summary(read_metadata(settings.data_dir, name), as_json=False)
    register(settings, name, factory)


def synthesise(
    settings: Settings, name: str, segments: int, seed: int, centre: tuple[float, float], stages: Stages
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
    settings = settings_of(ctx)
    if verify:
        artifact = load_network(settings.data_dir, name, version)
        metadata = artifact.metadata
    else:
        metadata = read_metadata(settings.data_dir, name, version)
    print_summary(metadata, as_json)
    if verify and not as_json:
        typer.echo(f"verified  content hash matches ({metadata['version']})")


@network_cli.command("list")
def network_list(ctx: typer.Context) -> None:
    """List stored networks."""
    settings = settings_of(ctx)
    names = list_networks(settings.data_dir)
    rows = []
    for name in names:
        metadata = read_metadata(settings.data_dir, name)
        rows.append([name, metadata["version"], f"{metadata['segments']:,}", f"{metadata['turns']:,}"])
    print_table(
        ["name", "version", "segments", "turns"],
        rows,
        empty=f"no networks in {settings.data_dir}",
        right=frozenset({"segments", "turns"}),
    )
