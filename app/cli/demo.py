"""``procab demo``: what ``make run`` does."""

from __future__ import annotations

import typer

from app.cli.common import Progress, Stages, cli, open_database, settings_of
from app.cli.data import print_training_result
from app.cli.network import print_summary, synthesise
from app.db.engine import database_url
from app.demo import run_demo
from app.jobs.executors import LocalExecutor


@cli.command("demo")
def demo(ctx: typer.Context) -> None:
    """Build the embedded demo: a synthetic city, simulated drivers in the database, a training job, and a
    prediction from the active weights."""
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
    typer.echo(
        f"new trip   personalised MAP route ({result.served_from} weights) covers {result.map_route_match:.0%} "
        f"of the true route (fastest route: {result.fastest_route_match:.0%})"
    )
    typer.echo(
        f"halfway    true destination {'is' if result.destination_found else 'is not'} in the top-3 predicted places"
    )
    typer.echo("")
    typer.echo(f"Data under {settings.data_dir}; database {database_url(settings)}.")
    typer.echo(f"Look around: .venv/bin/procab --data-dir {settings.data_dir} weights list")
