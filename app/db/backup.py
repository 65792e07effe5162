"""A deployment's backup and restore: every table's rows and the network artifacts in one file.

``procab db backup FILE`` writes a tar holding ``manifest.json`` (format, schema revision, the backend it came
from, each table's columns and row count), ``tables/<name>.jsonl.gz`` (a JSON array per row, in primary-key
order) and ``data/networks/…`` (the artifacts the networks rows point at). The rows are read from one
consistent snapshot: SQLite's own online backup of the file first, PostgreSQL's repeatable-read transaction.
The format is the same for both backends, so a backup of the embedded SQLite file restores into PostgreSQL.

``procab db restore FILE`` migrates the target to the backup's revision (it must be procab's own: restore a
backup with the version that made it, then ``procab db upgrade``), refuses a database that holds rows already,
copies the artifacts, and inserts every row in one transaction (all or nothing); PostgreSQL's id sequences
then continue after the restored ids. The serving-generation counter is not copied: the restore raises it.
"""

from __future__ import annotations

import base64
import gzip
import io
import json
import os
import sqlite3
import tarfile
import tempfile
import time
from collections.abc import Callable, Iterator
from datetime import datetime
from pathlib import Path, PurePosixPath
from typing import Any

from sqlalchemy import Connection, Engine, LargeBinary, Table, func, select, text, update
from sqlalchemy.engine import make_url

from app.db.base import Base, UTCDateTime
from app.db.engine import make_engine
from app.db.migrate import current_revision, head_revision, upgrade
from models.errors import ProcabError

FORMAT = 1
#: tables whose rows a backup does not carry (the restore's own writes raise the counter)
NOT_COPIED = frozenset({"serving_generation"})
BATCH = 1000


class BackupError(ProcabError):
    """A backup that cannot be written or restored (the message says why)."""


def _tables() -> list[Table]:
    import app.db.tables  # noqa: F401  (registers every table on Base.metadata)

    return [t for t in Base.metadata.sorted_tables if t.name not in NOT_COPIED]


def _encoder(table: Table) -> Callable[[tuple[Any, ...]], list[Any]]:
    kinds = [("time" if isinstance(c.type, UTCDateTime) else "bytes" if isinstance(c.type, LargeBinary) else "")
             for c in table.columns]  # fmt: skip

    def encode(row: tuple[Any, ...]) -> list[Any]:
        out = []
        for kind, value in zip(kinds, row, strict=True):
            if value is not None and kind == "time":
                value = value.isoformat()
            elif value is not None and kind == "bytes":
                value = base64.b64encode(value).decode("ascii")
            out.append(value)
        return out

    return encode


def _decoder(table: Table) -> Callable[[list[Any]], dict[str, Any]]:
    columns = list(table.columns)

    def decode(values: list[Any]) -> dict[str, Any]:
        row = {}
        for column, value in zip(columns, values, strict=True):
            if value is not None and isinstance(column.type, UTCDateTime):
                value = datetime.fromisoformat(value)
            elif value is not None and isinstance(column.type, LargeBinary):
                value = base64.b64decode(value)
            row[column.name] = value
        return row

    return decode


def _snapshot(url: str, folder: Path) -> Engine:
    """An engine on a consistent copy of the database: SQLite's online backup into ``folder``, or the server."""
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite":
        return make_engine(url)
    copy = folder / "snapshot.db"
    with sqlite3.connect(parsed.database or ":memory:") as source, sqlite3.connect(copy) as target:
        source.backup(target)
    return make_engine(f"sqlite:///{copy}")


def backup(url: str, data_dir: Path, target: Path, say: Callable[[str], None] = lambda line: None) -> dict[str, Any]:
    """Write the backup of the database at ``url`` and the artifacts under ``data_dir`` to ``target``
    (atomically: a failed backup leaves no file); returns its manifest."""
    engine = make_engine(url)
    revision = current_revision(engine)
    engine.dispose()
    if revision != head_revision():
        raise BackupError(f"the database is at revision {revision or 'base'}, not {head_revision()}: "
                          "run `procab db upgrade` first")  # fmt: skip
    target = target.resolve()
    target.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=target.parent, prefix=".procab-backup-") as scratch:
        folder = Path(scratch)
        (folder / "tables").mkdir()
        source = _snapshot(url, folder)
        counts: dict[str, int] = {}
        try:
            with source.connect() as connection:
                if source.dialect.name == "postgresql":
                    connection = connection.execution_options(isolation_level="REPEATABLE READ")
                with connection.begin():
                    for table in _tables():
                        counts[table.name] = _dump(connection, table, folder / "tables" / f"{table.name}.jsonl.gz")
                        say(f"table {table.name}: {counts[table.name]:,} rows")
        finally:
            source.dispose()
        manifest = {
            "format": FORMAT,
            "revision": revision,
            "backend": make_url(url).get_backend_name(),
            "created_at": datetime.now().astimezone().isoformat(),
            "tables": {t.name: {"columns": [c.name for c in t.columns], "rows": counts[t.name]} for t in _tables()},
        }
        partial = folder / "backup.tar"
        networks = Path(data_dir) / "networks"
        files = 0
        with tarfile.open(partial, "w") as tar:
            _add_bytes(tar, "manifest.json", json.dumps(manifest, indent=2).encode())
            for path in sorted((folder / "tables").iterdir()):
                tar.add(path, arcname=f"tables/{path.name}")
            if networks.is_dir():
                for path in sorted(networks.rglob("*")):
                    if path.is_file():
                        tar.add(path, arcname=f"data/networks/{path.relative_to(networks).as_posix()}")
                        files += 1
        os.replace(partial, target)
    say(f"wrote {target} ({target.stat().st_size / 2**20:.1f} MB: {sum(counts.values()):,} rows, "
        f"{files} artifact files) in {time.perf_counter() - started:.1f} s")  # fmt: skip
    return manifest


def _dump(connection: Connection, table: Table, path: Path) -> int:
    encode, rows = _encoder(table), 0
    query = select(table).order_by(*table.primary_key.columns)
    with gzip.open(path, "wt", encoding="utf-8") as out:
        for row in connection.execution_options(yield_per=BATCH).execute(query):
            out.write(json.dumps(encode(tuple(row)), allow_nan=True, separators=(",", ":")))
            out.write("\n")
            rows += 1
    return rows


def _add_bytes(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime = len(data), int(time.time())
    tar.addfile(info, io.BytesIO(data))


def _rows(tar: tarfile.TarFile, name: str) -> Iterator[list[Any]]:
    member = tar.extractfile(f"tables/{name}.jsonl.gz")
    if member is None:
        raise BackupError(f"the backup has no rows of table {name}")
    with gzip.open(member, "rt", encoding="utf-8") as lines:
        for line in lines:
            yield json.loads(line)


def restore(url: str, data_dir: Path, source: Path, say: Callable[[str], None] = lambda line: None) -> dict[str, Any]:
    """Restore the backup ``source`` into the database at ``url`` (new or empty) and ``data_dir``; returns
    the manifest. Nothing is written to the database unless every row goes in."""
    started = time.perf_counter()
    try:
        tar = tarfile.open(source, "r")
    except (OSError, tarfile.TarError) as exc:
        raise BackupError(f"{source}: not a procab backup ({exc})") from None
    with tar:
        try:
            manifest = json.loads(tar.extractfile("manifest.json").read())  # type: ignore[union-attr]
        except (KeyError, AttributeError, ValueError):
            raise BackupError(f"{source}: not a procab backup (no manifest.json)") from None
        if manifest.get("format") != FORMAT:
            raise BackupError(f"{source}: backup format {manifest.get('format')}, this procab reads {FORMAT}")
        if manifest.get("revision") != head_revision():
            raise BackupError(
                f"{source} holds schema revision {manifest.get('revision')}; this procab is at {head_revision()}: "
                "restore it with the procab version that wrote it, then run `procab db upgrade`"
            )
        tables = _tables()
        for table in tables:
            stored = manifest["tables"].get(table.name, {}).get("columns")
            if stored != [c.name for c in table.columns]:
                raise BackupError(f"{source}: table {table.name}'s columns differ from this procab's")
        upgrade(url)
        engine = make_engine(url)
        try:
            with engine.connect() as connection:
                held = {t.name: connection.scalar(select(func.count()).select_from(t)) or 0 for t in tables}
            if any(held.values()):
                shown = ", ".join(f"{n:,} {name}" for name, n in held.items() if n)
                raise BackupError(f"the database already holds rows ({shown}): restore into a new, empty database")
            files = _restore_artifacts(tar, Path(data_dir))
            with engine.begin() as connection:
                for table in tables:
                    rows = _insert(connection, table, _rows(tar, table.name))
                    say(f"table {table.name}: {rows:,} rows")
                if engine.dialect.name == "postgresql":
                    _continue_sequences(connection, tables)
        finally:
            engine.dispose()
    say(f"restored {source} ({sum(t['rows'] for t in manifest['tables'].values()):,} rows, {files} artifact "
        f"files) in {time.perf_counter() - started:.1f} s")  # fmt: skip
    return dict(manifest)


def _restore_artifacts(tar: tarfile.TarFile, data_dir: Path) -> int:
    """The backup's network artifacts written under ``data_dir`` (one already there must be identical)."""
    members = [m for m in tar.getmembers() if m.isfile() and m.name.startswith("data/networks/")]
    planned = []
    for member in members:
        relative = PurePosixPath(member.name).relative_to("data")
        if ".." in relative.parts:
            raise BackupError(f"the backup names a file outside the data directory: {member.name}")
        handle = tar.extractfile(member)
        assert handle is not None
        data = handle.read()
        destination = data_dir.joinpath(*relative.parts)
        if destination.exists() and destination.read_bytes() != data:
            if relative.name == "CURRENT":  # which version is current: the backup's
                planned.append((destination, data))
                continue
            raise BackupError(f"{destination} exists with other contents: restore into a new data directory")
        planned.append((destination, data))
    for destination, data in planned:
        destination.parent.mkdir(parents=True, exist_ok=True)
        partial = destination.with_name(destination.name + ".restoring")
        partial.write_bytes(data)
        os.replace(partial, destination)
    return len(planned)


def _insert(connection: Connection, table: Table, rows: Iterator[list[Any]]) -> int:
    """Insert ``rows`` in batches; a column that refers to its own table is filled in after every row is in
    (a row may point at one with a higher id)."""
    decode = _decoder(table)
    own = [fk.parent.name for fk in table.foreign_keys if fk.column.table is table]
    keys = [c.name for c in table.primary_key.columns]
    later: list[dict[str, Any]] = []
    count, batch = 0, []
    for values in rows:
        row = decode(values)
        if own and any(row[name] is not None for name in own):
            later.append({**{k: row[k] for k in keys}, **{name: row[name] for name in own}})
            row = {**row, **dict.fromkeys(own)}
        batch.append(row)
        if len(batch) >= BATCH:
            connection.execute(table.insert(), batch)
            count, batch = count + len(batch), []
    if batch:
        connection.execute(table.insert(), batch)
        count += len(batch)
    for row in later:
        where = [table.c[k] == row[k] for k in keys]
        connection.execute(update(table).where(*where).values({name: row[name] for name in own}))
    return count


def _continue_sequences(connection: Connection, tables: list[Table]) -> None:
    """PostgreSQL: each serial id's sequence continues after the largest restored id."""
    for table in tables:
        for column in table.primary_key.columns:
            if column.autoincrement is True or (column.autoincrement == "auto" and column.type.python_type is int):
                connection.execute(
                    text(
                        f"SELECT setval(pg_get_serial_sequence('{table.name}', '{column.name}'), "
                        f"COALESCE((SELECT MAX({column.name}) FROM {table.name}), 0) + 1, false)"
                    )
                )
