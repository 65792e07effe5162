"""``procab demo``: what ``make run`` does."""

from __future__ import annotations

from typing import Annotated

import typer

from app.cli.common import Progress, Stages, cli, open_database, settings_of
from app.cli.data import print_training_result
from app.cli.network import print_summary, synthesise
from app.db.engine import database_url
from app.demo import DEMO_KEYS_FILE, demo_keys, run_demo
from app.jobs.executors import LocalExecutor


@cli.command("demo")
def demo(
    ctx: typer.Context,
    host: Annotated[str, typer.Option(help="Where the API will serve (for the addresses printed).")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=1, max=65535, help="The API's port (for the addresses printed).")] = 8000,
) -> None:
    """Build the embedded demo: a synthetic city, simulated drivers in the database, a training job, and
    predictions for new trips from the active weights (routes against fastest and shortest, destinations
    as the trips unfold)."""
    settings = settings_of(ctx)
    stages = Stages()
    metadata = synthesise(
        settings, settings.demo_network, settings.demo_segments, settings.demo_seed, (-8.611, 41.1496), stages
    )
    print_summary(metadata, as_json=False)
    stages(f"opening the database ({database_url(settings)}) and migrating it")
    factory = open_database(settings)
    show = Progress("training")
    try:
        result = run_demo(
            factory, settings.data_dir, settings.demo_network, settings.demo_seed, LocalExecutor(), stages, show
        )
    finally:
        show.close()
    stages("done")
    typer.echo("")
    typer.echo(f"trained    job {result.job_id} on {result.users} simulated drivers in 2 groups")
    print_training_result(result.training)
    typer.echo(
        f"recovery   cosine(population θ, planted) = {result.population_cosine:.3f}; "
        f"median per-driver cosine {result.user_cosine_median:.3f}"
    )
    matches = result.route_match
    typer.echo(
        f"new trips  {result.held_out} more trips of the drivers (not stored; {result.served_from} weights): the "
        f"personalised route covers "
        f"{matches['personalised']:.0%} of the driven one, fastest {matches['fastest']:.0%}, shortest "
        f"{matches['shortest']:.0%}"
    )
    names = {0.0: "at the start", 0.25: "after a quarter", 0.5: "halfway", 0.75: "at three quarters"}
    narrowing = " → ".join(f"{p:.0%} {names.get(f, f'at {f:.0%}')}" for f, p in result.destination_probability.items())
    typer.echo(f"destination  P(within 300 m of where the trip ends): {narrowing}")
    typer.echo(
        "             in the top 3 places: " + " → ".join(f"{share:.0%}" for share in result.destination_top3.values())
    )
    keys = demo_keys(factory, settings.data_dir, result.example_user)
    client_key, admin_key = keys.client, keys.admin
    origin, destination = result.example_origin, result.example_destination
    typer.echo("")
    typer.echo(f"Data under {settings.data_dir}; database {database_url(settings)}.")
    if keys.reused:
        typer.echo(f"The demo's keys, as before (kept in {settings.data_dir / DEMO_KEYS_FILE}):")
    else:
        typer.echo(f"New demo keys (kept in {settings.data_dir / DEMO_KEYS_FILE}; earlier demo keys revoked):")
    typer.echo(f"A client key for {result.example_user}: {client_key}")
    typer.echo(f"An admin key:                    {admin_key}")
    base = f"http://{host}:{port}"
    typer.echo(f"Once the API serves (make run starts it on {host}:{port}):")
    typer.echo(f"  open {base}/map#key={admin_key} for the map (click an origin, then a destination)")
    typer.echo(
        f"  curl -H 'Authorization: Bearer {client_key}' "
        f"'{base}/v1/routes?origin={origin[0]:.6f},{origin[1]:.6f}"
        f"&destination={destination[0]:.6f},{destination[1]:.6f}&user_id={result.example_user}&alternatives=2'"
    )
    typer.echo(f"  curl -X POST -H 'Authorization: Bearer {admin_key}' {base}/v1/admin/retrain")
    typer.echo(f"  open {base}/docs for the whole API")
