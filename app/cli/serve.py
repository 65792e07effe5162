"""``procab serve`` (the HTTP API under uvicorn) and ``procab keys`` (API keys)."""

from __future__ import annotations

import copy
import errno
import logging
import os
import socket
import sys
from typing import Annotated, Any

import typer
import uvicorn
import uvicorn.config
from sqlalchemy import select

from app.api.protocol import HeaderDeadlineProtocol
from app.auth import new_key
from app.cli.common import cli, open_database, print_table, settings_of
from app.db import queries
from app.db.engine import database_url, transaction
from app.db.tables import ApiKey, User
from models.errors import ProcabError

keys_cli = typer.Typer(no_args_is_help=True, help="API keys: create, list, revoke.")
cli.add_typer(keys_cli, name="keys")


@cli.command("serve")
def serve(
    ctx: typer.Context,
    host: Annotated[str, typer.Option(help="Interface to listen on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=1, max=65535, help="Port to listen on.")] = 8000,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes (uvicorn's), each answering any request.")] = 1,
    access_log: Annotated[
        bool, typer.Option(help="A log line per request (off by default: /metrics counts requests).")
    ] = False,
) -> None:
    """Serve the HTTP API (see /docs). Any worker process answers any request: trip state lives in the
    database."""
    settings = settings_of(ctx)
    _check_listen(host, port)  # before anything starts: one line, not a traceback after "startup complete"
    open_database(settings)  # migrates the embedded SQLite file, or checks the server's revision
    # Worker processes build the app from the environment: hand them this command's settings.
    os.environ["PROCAB_DATA_DIR"] = str(settings.data_dir)
    os.environ["PROCAB_DATABASE_URL"] = database_url(settings)
    os.environ["PROCAB_HEADER_TIMEOUT_S"] = str(settings.header_timeout_s)  # read by the protocol in each worker
    uvicorn.run(
        "app.api:create_app",
        factory=True,
        host=host,
        port=port,
        workers=workers,
        log_level="info",
        access_log=access_log,
        # A worker's start (imports, the app) on a busy machine can take longer than uvicorn's default health
        # check allows, and the supervisor would kill it as dead at every start.
        timeout_worker_healthcheck=120,
        # On SIGTERM in-flight requests get this long, then uvicorn cancels them and the process exits.
        timeout_graceful_shutdown=settings.shutdown_timeout_s,
        timeout_keep_alive=5,  # idle keep-alive connections are closed after 5 s
        limit_concurrency=settings.max_connections,  # beyond it, 503 at once
        http=HeaderDeadlineProtocol,  # a request's head within PROCAB_HEADER_TIMEOUT_S, or 408
        log_config=_log_config(),
    )
    # Background work still running (a network loading, a factorisation: compiled code that cannot be
    # interrupted) is not waited for: the server has stopped answering, so nothing needs it.
    _exit_now()


def _log_config() -> dict[str, Any]:
    """uvicorn's logging, with procab's own loggers (start-up progress, networks loaded and evicted) beside it."""
    config = copy.deepcopy(uvicorn.config.LOGGING_CONFIG)
    for name in ("app", "models"):
        config["loggers"][name] = {"handlers": ["default"], "level": "INFO", "propagate": False}
    return config


def _exit_now() -> None:
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    os._exit(0)


def _check_listen(host: str, port: int) -> None:
    """A ``ProcabError`` naming the address when ``host:port`` cannot be listened on (taken, or not this
    machine's), with uvicorn's own socket options."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise ProcabError(f"cannot listen on {host}:{port}: {exc.strerror} (--host)") from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as exc:
            hint = (
                "another server listens there: stop it or pick another --port"
                if exc.errno == errno.EADDRINUSE
                else "--host"
            )
            raise ProcabError(f"cannot listen on {host}:{port}: {exc.strerror} ({hint})") from None


@keys_cli.command("create")
def keys_create(
    ctx: typer.Context,
    role: Annotated[
        str,
        typer.Option(
            help="The key's role: admin (training, incidents, every user) or client (predictions, live trips)."
        ),
    ] = "client",
    user: Annotated[str | None, typer.Option(help="Bind a client key to this user (it may act only for them).")] = None,
    name: Annotated[str, typer.Option(help="A note to recognise the key by.")] = "",
) -> None:
    """Create an API key; it is printed once and stored only as a digest."""
    if role not in ("admin", "client"):
        raise typer.BadParameter("role must be admin or client")
    factory = open_database(settings_of(ctx))
    with transaction(factory) as session:
        key, key_id = new_key(session, role=role, user=user, name=name)
    typer.echo(key)
    typer.echo(
        f"key {key_id}: {role}" + (f" for user {user}" if user else "") + " (store it now: it is not kept)", err=True
    )


@keys_cli.command("list")
def keys_list(ctx: typer.Context) -> None:
    """Keys by id, with role, user and whether revoked (never the keys themselves)."""
    factory = open_database(settings_of(ctx))
    with factory() as session:
        rows = session.execute(select(ApiKey, User.external_id).outerjoin(User, User.id == ApiKey.user_id)).all()
    print_table(
        ["id", "key", "role", "user", "state", "name"],
        [
            [
                row.id,
                f"{row.prefix}…",
                row.role,
                user or "-",
                f"revoked {row.revoked_at:%Y-%m-%d}" if row.revoked_at else "active",
                row.name,
            ]
            for row, user in rows
        ],
        empty="no keys (procab keys create)",
        right=frozenset({"id"}),
    )


@keys_cli.command("revoke")
def keys_revoke(
    ctx: typer.Context, key_id: Annotated[int, typer.Argument(help="The key's id, as procab keys list shows it.")]
) -> None:
    """Revoke an API key: requests that send it are refused (401) from then on."""
    factory = open_database(settings_of(ctx))
    with transaction(factory) as session:
        queries.revoke_api_key(session, key_id=key_id)
    typer.echo(f"key {key_id} revoked")
