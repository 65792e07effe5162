"""The ``procab`` command line: one module per group of commands, all on ``app.cli.common.cli``."""

from __future__ import annotations

import sys

import typer
from typer.exceptions import TyperException

from app.cli import data, demo, evaluate, network, serve, speeds, trips  # noqa: F401  (each registers its commands)
from app.cli.common import cli
from models.errors import ProcabError

__all__ = ["cli", "main"]


def main() -> None:
    """Console entry point: domain errors and usage mistakes (an unknown command, a bad option) become one
    ``error: …`` line and exit status 2; nothing the user typed produces a traceback."""
    import click
    import sqlalchemy.exc

    from app.threads import single_threaded_blas

    single_threaded_blas()
    try:
        status = cli(standalone_mode=False, prog_name="procab")
    except ProcabError as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except sqlalchemy.exc.OperationalError as exc:  # the database is down, unreachable or refuses us
        reason = str(exc.orig).strip().splitlines()[0] if exc.orig is not None else str(exc).splitlines()[0]
        typer.echo(f"error: cannot use the database: {reason}", err=True)
        sys.exit(2)
    except typer.Abort:
        sys.exit(1)
    except (TyperException, click.ClickException) as exc:  # typer vendors its own click: both kinds
        format_message = getattr(exc, "format_message", None)
        message = format_message() if callable(format_message) else str(exc)
        if type(exc).__name__ == "NoArgsIsHelpError":  # a group run bare: its help (printed already, or here)
            if message.strip():
                typer.echo(message, err=True)
            sys.exit(2)
        context = getattr(exc, "ctx", None)  # a usage mistake knows the (sub)command it was made in
        where = getattr(context, "command_path", None) or "procab"
        typer.echo(f"error: {message} (see {where} --help)", err=True)
        sys.exit(2)
    if isinstance(status, int) and status:  # typer.Exit(code) inside a command
        sys.exit(status)
