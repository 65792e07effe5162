"""Matched trips on disk until the database holds them: ``trips/NETWORK/NAME.jsonl``, one trip per line."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from app.io.artifacts import validate_name, write_atomically


def trip_record(trace: Any, result: Any, network_version: str) -> dict[str, Any]:
    """One stored trip: raw points, matched pieces and match quality."""
    start = float(trace.points[0, 2])
    return {
        "trip": trace.trip,
        "user": trace.user,
        "network_version": network_version,
        "start_time": None if start != start else start,  # NaN when the source has no times
        "points": [[float(x), float(y), None if t != t else float(t)] for x, y, t in trace.points],
        "pieces": [[int(s) for s in piece.segments] for piece in result.pieces],
        "matched_share": round(float(result.matched_share), 4),
        "outliers": result.outliers,
        "off_map": result.off_map,
        "breaks": result.breaks,
        "stationary": result.stationary,
    }


def save_trips(data_dir: Path, network: str, name: str, records: Iterable[dict[str, Any]]) -> Path:
    """Write records atomically (a reader never sees half a file)."""
    validate_name(network)
    validate_name(name)
    directory = Path(data_dir) / "trips" / network
    directory.mkdir(parents=True, exist_ok=True)
    target = directory / f"{name}.jsonl"

    def write(handle: Any) -> None:
        for record in records:
            handle.write((json.dumps(record, separators=(",", ":")) + "\n").encode())

    write_atomically(target, write)
    return target


def load_trips(data_dir: Path, network: str, name: str) -> list[dict[str, Any]]:
    path = Path(data_dir) / "trips" / validate_name(network) / f"{validate_name(name)}.jsonl"
    with path.open(encoding="utf-8") as handle:
        return [json.loads(line) for line in handle if line.strip()]
