"""Timing helpers shared by the benchmarks."""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]


def shared_data(relative: str) -> Path | None:
    root = Path(os.environ.get("PROCAB_SHARED_DATA_DIR", REPO.parent / "shared" / "data"))
    path = root / relative
    return path if path.exists() else None


def median_seconds(run: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    """Median wall time of ``repeats`` calls, and the last call's result."""
    times = []
    result = None
    for _ in range(repeats):
        started = time.perf_counter()
        result = run()
        times.append(time.perf_counter() - started)
    return statistics.median(times), result


def report(title: str, rows: list[tuple[str, str]]) -> None:
    width = max(len(label) for label, _ in rows)
    print(f"\n## {title}")
    for label, value in rows:
        print(f"  {label:<{width}}  {value}")
