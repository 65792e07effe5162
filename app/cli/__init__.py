"""The ``procab`` command line: one module per group of commands, all on ``app.cli.common.cli``."""

from __future__ import annotations

import sys

import typer

from app.cli import data, demo, evaluate, network, serve, trips  # noqa: F401  (each registers its commands)
from app.cli.common import cli
from models.errors import ProcabError

__all__ = ["cli", "main"]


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
