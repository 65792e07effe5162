"""``procab db|users|train|jobs|weights|worker``: the database and the offline training jobs."""

from __future__ import annotations

import csv
import json
import os
from datetime import timedelta
from pathlib import Path
from typing import Annotated, Any

import typer
from sqlalchemy import select

from app.catalog import register_current_network
from app.cli.common import Progress, cli, open_database, print_table, settings_of
from app.db import queries
from app.db.engine import database_url, make_engine, transaction
from app.db.migrate import current_revision, downgrade, head_revision, upgrade
from app.db.tables import Network, TrainingJob
from app.jobs.executors import executor_from
from app.jobs.training import TrainingParameters
from app.jobs.worker import run_worker, train_now
from app.settings import Settings
from models.errors import ProcabError

db_cli = typer.Typer(no_args_is_help=True, help="The database: migrations, backup and restore.")
users_cli = typer.Typer(no_args_is_help=True, help="Users and their demographic groups.")
jobs_cli = typer.Typer(no_args_is_help=True, help="Training jobs.")
weights_cli = typer.Typer(no_args_is_help=True, help="Learned weights: list, activate (roll back).")
cli.add_typer(db_cli, name="db")
cli.add_typer(users_cli, name="users")
cli.add_typer(jobs_cli, name="jobs")
cli.add_typer(weights_cli, name="weights")


@db_cli.command("upgrade")
def db_upgrade(ctx: typer.Context, revision: Annotated[str, typer.Argument(help="Target revision.")] = "head") -> None:
    """Migrate the database to a revision (default: the newest)."""
    url = database_url(settings_of(ctx))
    upgrade(url, revision)
    typer.echo(f"database at revision {current_revision(make_engine(url))}")


@db_cli.command("downgrade")
def db_downgrade(
    ctx: typer.Context, revision: Annotated[str, typer.Argument(help="Target revision, or base.")]
) -> None:
    """Migrate the database down to a revision (base removes every table)."""
    url = database_url(settings_of(ctx))
    downgrade(url, revision)
    typer.echo(f"database at revision {current_revision(make_engine(url)) or 'base'}")


@db_cli.command("current")
def db_current(ctx: typer.Context) -> None:
    """Show the database's revision and the newest one."""
    url = database_url(settings_of(ctx))
    typer.echo(f"database {current_revision(make_engine(url)) or 'base'} · newest {head_revision()}")


@db_cli.command("backup")
def db_backup(
    ctx: typer.Context, file: Annotated[Path, typer.Argument(help="The backup file to write (a tar).")]
) -> None:
    """Back up the deployment: every table's rows from one consistent snapshot and the network artifacts, in
    one file (SQLite's and PostgreSQL's alike; restore it with procab db restore)."""
    from app.db.backup import backup

    settings = settings_of(ctx)
    url = database_url(settings)
    if url.startswith("sqlite"):
        upgrade(url)
    backup(url, settings.data_dir, file, say=typer.echo)


@db_cli.command("restore")
def db_restore(
    ctx: typer.Context, file: Annotated[Path, typer.Argument(help="A backup written by procab db backup.")]
) -> None:
    """Restore a backup into a new or empty database and data directory (all rows in one transaction; a
    database that holds rows already is refused)."""
    from app.db.backup import restore

    if not file.is_file():
        raise ProcabError(f"{file}: no such backup file")
    settings = settings_of(ctx)
    restore(database_url(settings), settings.data_dir, file, say=typer.echo)


@users_cli.command("delete")
def users_delete(ctx: typer.Context, user: Annotated[str, typer.Argument(help="The user's id.")]) -> None:
    """Delete a user and everything stored about them (trips, live trips and points, user weights, bound API
    keys), in one transaction. Running API processes stop serving them at once."""
    factory = open_database(settings_of(ctx))
    with transaction(factory) as session:
        removed = queries.delete_user(session, user=user)
    counts = ", ".join(f"{count:,} {what.replace('_', ' ')}" for what, count in removed["deleted"].items())
    typer.echo(f"deleted    user {user}: {counts}")


@users_cli.command("import")
def users_import(
    ctx: typer.Context,
    file: Annotated[Path, typer.Argument(help="CSV with a user_id column, optionally group, and attributes.")],
    group_by: Annotated[
        str | None, typer.Option(help="Comma-separated attribute columns whose values form the group key.")
    ] = None,
) -> None:
    """Import users' demographic attributes. The group key is the 'group' column, else the values of the
    --group-by columns joined by '/', else 'default'. All rows or none are stored."""
    rows = _read_users(file, [c.strip() for c in group_by.split(",")] if group_by else [])
    factory = open_database(settings_of(ctx))
    with transaction(factory) as session:
        created, updated = queries.upsert_users(session, rows=rows)
    groups = sorted({group for _, group, _ in rows})
    typer.echo(f"users      {created:,} created, {updated:,} updated; {len(groups)} groups: {', '.join(groups[:10])}")


def _read_users(path: Path, group_by: list[str]) -> list[tuple[str, str, dict[str, Any]]]:
    try:
        handle = path.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise ProcabError(f"{path}: {exc.strerror}") from None
    with handle:
        reader = csv.DictReader(handle)
        columns = reader.fieldnames or []
        if "user_id" not in columns:
            raise ProcabError(f"{path}: needs a user_id column (has: {', '.join(columns) or 'none'})")
        missing = [c for c in group_by if c not in columns]
        if missing:
            raise ProcabError(f"{path}: --group-by names missing columns: {', '.join(missing)}")
        rows, seen = [], set()
        for line, record in enumerate(reader, start=2):
            user = (record.get("user_id") or "").strip()
            if not user:
                raise ProcabError(f"{path}:{line}: empty user_id")
            if user in seen:
                raise ProcabError(f"{path}:{line}: user {user!r} appears twice")
            seen.add(user)
            attributes = {k: v for k, v in record.items() if k not in ("user_id", "group") and k is not None}
            if record.get("group"):
                group = record["group"].strip()
            elif group_by:
                group = "/".join((record.get(c) or "").strip() for c in group_by)
            else:
                group = "default"
            rows.append((user, group, attributes))
    return rows


@cli.command("train")
def train(
    ctx: typer.Context,
    network: Annotated[str, typer.Option(help="Stored network whose trips to learn from.")],
    users: Annotated[
        str | None, typer.Option(help="Comma-separated user ids: refit only them, toward their groups.")
    ] = None,
    executor: Annotated[
        str | None,
        typer.Option(help="Where the fits run: local, local:N (N processes) or dask://HOST:PORT (default: local)."),
    ] = None,
    queue: Annotated[bool, typer.Option("--queue", help="Only queue the job, for a procab worker to run.")] = False,
    seed: Annotated[int, typer.Option(help="Seed of the shrinkage-strength sampling.")] = 0,
    max_iter: Annotated[int, typer.Option(min=1, help="Iteration budget per fit.")] = 100,
    types: Annotated[
        str, typer.Option(help="Latent driver types by EM: a number K (0: none) or 'auto' (K by BIC).")
    ] = "0",
    attributes: Annotated[
        str | None,
        typer.Option(
            help="Comma-separated columns of the users file (procab users import) to learn preferences from "
            "(age, vehicle, …)."
        ),
    ] = None,
    attribute_features: Annotated[
        str | None,
        typer.Option(help="Comma-separated road features the attributes act on (default: time, road classes, turns)."),
    ] = None,
) -> None:
    """Learn population, group and per-user weights from the stored trips, and activate them."""
    settings = settings_of(ctx)
    factory = open_database(settings)
    chosen = [u.strip() for u in users.split(",") if u.strip()] if users else []
    if types != "auto" and not types.isdigit():
        raise ProcabError(f"--types takes a whole number or 'auto', not {types!r}")
    columns = [c.strip() for c in attributes.split(",") if c.strip()] if attributes else []
    crossed = [c.strip() for c in attribute_features.split(",") if c.strip()] if attribute_features else []
    parameters = TrainingParameters.from_json(
        {
            "seed": seed,
            "max_iter": max_iter,
            "users": chosen,
            "types": types if types == "auto" else int(types),
            "attributes": columns,
            "attribute_features": crossed,
        }
    )
    if parameters.types and chosen:
        raise ProcabError("--types needs a full training (no --users)")
    if (columns or crossed) and chosen:
        raise ProcabError("--attributes needs a full training (no --users)")
    scope = "users" if chosen else "all"
    with transaction(factory) as session:
        network_id = register_current_network(session, settings.data_dir, network).id
    if queue:
        with transaction(factory) as session:
            job = queries.enqueue_job(session, network_id=network_id, scope=scope, parameters=parameters.to_json())
        typer.echo(f"queued job {job.id} ({scope}); `procab worker` runs it")
        return
    show = Progress("training")
    try:
        job_id, result = train_now(
            factory,
            data_dir=settings.data_dir,
            network_id=network_id,
            scope=scope,
            parameters=parameters,
            executor=executor_from(executor),
            on_progress=show,
        )
    finally:
        show.close()
    typer.echo(f"job        {job_id} succeeded on {result.get('executor')}")
    print_training_result(result)


def print_training_result(result: dict[str, Any]) -> None:
    typer.echo(
        f"weights    {result['weights']} rows active: population, {result['groups']} groups, {result['users']} users"
    )
    typer.echo(f"trips      {result['train_trips']:,} for training, {result['held_out_trips']:,} held out")
    types = result.get("types")
    if types:
        shares = ", ".join(f"{key} {share:.0%}" for key, share in types["mixing"].items())
        typer.echo(f"types      {types['k']} latent driver types ({shares}); BIC by K {types['bic']}")
    learned = result.get("attributes")
    if learned:
        state = (
            "switched off: they say nothing held-out drivers' trips show"
            if learned["switched_off"]
            else (f"effect prior {learned['effect_strength']:g} trips")
        )
        typer.echo(
            f"attributes {', '.join(learned['columns'])}: {len(learned['levels'])} levels, "
            f"{learned['combinations']} combinations served; {state}"
        )
    population = result.get("population") or {}
    if population.get("held_out_trips"):
        typer.echo(
            f"held out   mean log-likelihood {population['held_out_log_likelihood']:.2f} per trip; "
            f"MAP route match {population['route_match']:.1%} vs fastest {population['fastest_route_match']:.1%}"
        )


@cli.command("worker")
def worker(
    ctx: typer.Context,
    executor: Annotated[
        str | None, typer.Option(help="Where the fits run: local, local:N (N processes) or dask://HOST:PORT.")
    ] = None,
    once: Annotated[bool, typer.Option("--once", help="Stop when the queue is empty.")] = False,
    poll: Annotated[float, typer.Option(min=0.1, help="Seconds between looks at an empty queue.")] = 2.0,
) -> None:
    """Run queued training jobs (each claimed by exactly one worker; several workers may run)."""
    settings = settings_of(ctx)
    if settings.worker_nice and hasattr(os, "nice"):
        os.nice(settings.worker_nice)  # before the executor starts: its processes inherit it
    factory = open_database(settings)
    ran = run_worker(
        factory,
        data_dir=settings.data_dir,
        executor=executor_from(executor),
        once=once,
        poll_s=poll,
        say=lambda message: typer.echo(message, err=True),
        retention=_retention(settings),
    )
    typer.echo(f"worker ran {ran} jobs")


def _retention(settings: Settings) -> timedelta | None:
    days = settings.raw_points_retention_days
    return None if days is None else timedelta(days=days)


@jobs_cli.command("list")
def jobs_list(
    ctx: typer.Context, limit: Annotated[int, typer.Option(min=1, help="How many, newest first.")] = 20
) -> None:
    """Newest training jobs first."""
    factory = open_database(settings_of(ctx))
    with factory() as session:
        rows = session.execute(
            select(TrainingJob, Network.name)
            .join(Network, Network.id == TrainingJob.network_id)
            .order_by(TrainingJob.id.desc())
            .limit(limit)
        ).all()
    print_table(
        ["id", "status", "progress", "network", "scope", "created", "stage"],
        [
            [
                job.id,
                job.status,
                f"{job.progress:.0%}",
                name,
                job.scope,
                f"{job.created_at:%Y-%m-%d %H:%M:%S}",
                job.stage,
            ]
            for job, name in rows
        ],
        empty="no jobs",
        right=frozenset({"id", "progress"}),
    )


@jobs_cli.command("show")
def jobs_show(
    ctx: typer.Context, job_id: Annotated[int, typer.Argument(help="The job's id, as procab jobs list shows it.")]
) -> None:
    """One job: status, progress, parameters, result or error."""
    factory = open_database(settings_of(ctx))
    with factory() as session:
        job = queries.get_job(session, job_id=job_id)
        record = {column.name: getattr(job, column.name) for column in TrainingJob.__table__.columns}
    typer.echo(json.dumps(record, indent=2, default=str))


@weights_cli.command("list")
def weights_list(
    ctx: typer.Context,
    network: Annotated[str | None, typer.Option(help="Only this network.")] = None,
    limit: Annotated[int, typer.Option(min=1, help="How many, newest first.")] = 50,
) -> None:
    """Stored weights, newest first; * marks the active ones."""
    settings = settings_of(ctx)
    factory = open_database(settings)
    with factory() as session:
        network_id = queries.get_network(session, name=network).id if network else None
        rows = queries.list_weights(session, network_id=network_id, limit=limit)
    table = []
    for row, active in rows:
        metrics = row.metrics
        score = (
            f"{metrics['held_out_log_likelihood']:.2f} ({metrics['held_out_trips']} trips)"
            if metrics.get("held_out_trips")
            else f"– ({metrics.get('train_trips', 0)} train trips)"
        )
        bound = metrics.get("spectral_radius_bound")
        margin = f"{bound:.3f}" if bound is not None else "unknown"
        table.append(
            [
                "*" if active else "",
                row.id,
                row.scope,
                row.scope_key or "-",
                row.job_id if row.job_id is not None else "-",
                f"{row.created_at:%Y-%m-%d %H:%M:%S}",
                score,
                margin,
            ]
        )
    print_table(
        ["active", "id", "scope", "key", "job", "created", "held-out LL per trip", "ρ(A) ≤"],
        table,
        empty="no weights",
        right=frozenset({"id", "job"}),
    )


@weights_cli.command("activate")
def weights_activate(
    ctx: typer.Context,
    weights_id: Annotated[int, typer.Argument(help="The weights' id, as procab weights list shows it.")],
) -> None:
    """Serve this weights row for its scope again (roll back to an earlier training)."""
    factory = open_database(settings_of(ctx))
    with transaction(factory) as session:
        row = queries.activate_weights(session, weights_id=weights_id)
        typer.echo(f"active     weights {row.id} for {row.scope} {row.scope_key or ''}".rstrip())
