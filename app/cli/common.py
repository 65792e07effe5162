"""What every ``procab`` command shares: the root app, settings, progress lines, the database."""

from __future__ import annotations

import re
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import pydantic
import typer
from sqlalchemy.orm import Session, sessionmaker
from tqdm import tqdm

from app.db.engine import database_url, make_engine, session_factory
from app.db.migrate import is_current, upgrade
from app.settings import Settings, get_settings
from models.errors import ProcabError

cli = typer.Typer(no_args_is_help=True, add_completion=False, help="Procab: learn how people drive.")


def _flags_without_a_type() -> None:
    """Help that does not show a flag as taking a value: typer's rich help (0.29) prints ``--queue <bool>``
    for flags, which take none (its plain help already leaves the type out). A no-op where typer lacks the
    method."""
    import typer.core

    option = getattr(typer.core, "TyperOption", None)
    shown = getattr(option, "display_type_rich", None)
    if option is None or shown is None or getattr(shown, "procab_flags", False):
        return

    def display_type_rich(self: Any, ctx: Any) -> str | None:
        return None if getattr(self, "is_flag", False) or getattr(self, "count", False) else shown(self, ctx)

    display_type_rich.procab_flags = True  # type: ignore[attr-defined]
    option.display_type_rich = display_type_rich


_flags_without_a_type()


#: when the command began: every progress line of one command counts from it, so its lines come in time order
COMMAND_STARTED = time.perf_counter()


class Stages:
    """Prints each stage of a long command with the time elapsed since the command began."""

    def __init__(self) -> None:
        self.started = COMMAND_STARTED

    def __call__(self, message: str) -> None:
        typer.echo(f"[{time.perf_counter() - self.started:6.1f}s] {message}", err=True)


#: A stage's changing tail: "(5/309 fits)" (counted) or ": … iteration 7, objective …" (an iterative fit).
_COUNTED = re.compile(r"^(?P<stage>.*?) \((?P<done>\d+)/(?P<total>\d+)(?P<unit>[^)]*)\)$")
_ITERATING = re.compile(r"^(?P<stage>.*?):? (?P<detail>(?:[^:]* )?iteration \d+.*)$")


class Progress:
    """Progress of a long job: a bar on a terminal, else a line when a stage starts and ends and, while one
    runs, at most one line per ``every_s`` seconds — for counted stages ("(5/309 fits)") with the rate and
    an ETA, for iterative fits the latest iteration (for logs and CI)."""

    def __init__(self, label: str, *, every_s: float = 15.0) -> None:
        self.started = COMMAND_STARTED  # the lines' clock, shared with ``Stages``
        self.label = label
        self.every_s = every_s
        self.stage = ""
        self.stage_started = self.last_line = time.perf_counter()
        self.bar = (
            tqdm(total=100, bar_format=f"{label} {{bar}}| {{n:.0f}}% {{postfix}}", leave=False)
            if sys.stderr.isatty()
            else None
        )

    def __call__(self, fraction: float, message: str) -> None:
        now = time.perf_counter()
        counted, iterating = _COUNTED.match(message), _ITERATING.match(message)
        stage = message
        if counted is not None:
            stage = counted.group("stage")
        elif iterating is not None:  # "round 1/2: residuals iteration 3" belongs to "round 1/2: residuals"
            stage = self.stage if self.stage.startswith(iterating.group("stage")) else iterating.group("stage")
        if stage != self.stage:
            self.stage, self.stage_started = stage, now
            line = stage
        elif counted is not None:
            done, total = int(counted.group("done")), int(counted.group("total"))
            spent = now - self.stage_started
            if done >= total:
                line = f"{stage} ({total}/{total}{counted.group('unit')} in {spent:.1f} s)"
            elif now - self.last_line >= self.every_s and done > 0:
                left = spent / done * (total - done)
                line = f"{stage} ({done}/{total}{counted.group('unit')}, {done / spent:.1f}/s, ETA {left:.0f} s)"
            else:
                line = None
        elif iterating is not None and now - self.last_line >= self.every_s:
            line = f"{stage}: {iterating.group('detail')}"
        else:
            line = None
        if self.bar is not None:
            self.bar.n = round(100 * fraction)
            self.bar.set_postfix_str((line or message)[:70])
            return
        if line is not None:
            self.last_line = now
            typer.echo(f"[{now - self.started:6.1f}s] {self.label} {fraction:4.0%} {line}", err=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def print_table(headers: list[str], rows: list[list[Any]], *, empty: str, right: frozenset[str] = frozenset()) -> None:
    """Rows under their column headers, each column as wide as its widest cell (those named in ``right``
    aligned right, as numbers are); ``empty`` instead when there are none."""
    if not rows:
        typer.echo(empty)
        return
    cells = [[str(value) for value in row] for row in rows]
    widths = [max(len(headers[k]), *(len(row[k]) for row in cells)) for k in range(len(headers))]

    def line(values: list[str]) -> str:
        padded = [v.rjust(w) if h in right else v.ljust(w) for v, w, h in zip(values, widths, headers, strict=True)]
        return "  ".join(padded).rstrip()

    typer.echo(line(headers))
    for row in cells:
        typer.echo(line(row))


def settings_of(ctx: typer.Context) -> Settings:
    settings = ctx.obj
    assert isinstance(settings, Settings)
    return settings


@cli.callback()
def _root(
    ctx: typer.Context,
    data_dir: Annotated[
        Path | None, typer.Option("--data-dir", help="Data directory (default: $PROCAB_DATA_DIR or ./var).")
    ] = None,
    database: Annotated[
        str | None, typer.Option("--database", help="Database URL (default: $PROCAB_DATABASE_URL or SQLite).")
    ] = None,
) -> None:
    overrides: dict[str, Any] = {}
    if data_dir is not None:
        overrides["data_dir"] = data_dir
    if database is not None:
        overrides["database_url"] = database
    try:
        ctx.obj = get_settings(**overrides)
    except pydantic.ValidationError as exc:  # a bad PROCAB_* variable: say which and why, no traceback
        problems = "; ".join(
            f"PROCAB_{str(error['loc'][0]).upper()}={error.get('input')!s}: {error['msg']}" for error in exc.errors()
        )
        raise typer.BadParameter(problems, ctx=ctx, param_hint="the environment") from None


def open_database(settings: Settings) -> sessionmaker[Session]:
    """Sessions on the configured database. The embedded SQLite file is migrated on first use; any other
    database must have been migrated (``procab db upgrade``)."""
    url = database_url(settings)
    if url.startswith("sqlite"):
        upgrade(url)
    elif not is_current(url):
        raise ProcabError(f"the database at {_redact(url)} is not migrated: run `procab db upgrade`")
    return session_factory(make_engine(url))


def _redact(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


def choice(value: str, allowed: Any) -> Any:
    options = allowed.__args__
    if value not in options:
        raise ProcabError(f"{value!r} is not one of: {', '.join(options)}")
    return value
