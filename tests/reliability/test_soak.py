"""The soak benchmark's short version (``python -m benchmarks.soak --minutes 2``): two servers on PostgreSQL under
live trips, routes, predictions and a retrain — no 5xx or transport error, no acknowledged point lost, resident
memory flat after warm-up, descriptors and database connections steady. The p99's ratio is reported, not held
here: over two minutes on a machine whose other test worker runs at the same time it measures the neighbour;
``--hours 1`` holds it (docs/benchmarks.md)."""

from __future__ import annotations

import os
import re

import pytest

from tests.web.conftest import ARTIFACTS


def test_two_minutes_of_steady_load_stay_flat():
    if not os.environ.get("PROCAB_TEST_PG_URL"):
        pytest.skip("the soak runs on PostgreSQL: PROCAB_TEST_PG_URL")
    from benchmarks import soak

    verdict = soak.main(["--minutes", "2", "--out", str(ARTIFACTS)])
    assert verdict["5xx and transport errors"] == 0, verdict
    acked, lost = (
        int(v.replace(",", "")) for v in verdict["acknowledged points · trips with a point lost"].split(" · ")
    )
    assert acked > 500 and lost == 0, verdict
    growth = float(re.match(r"([-+\d.]+) %", verdict["rss growth after warm-up"]).group(1))  # type: ignore[union-attr]
    assert growth <= 100 * soak.RSS_GROWTH, verdict
    first, last = verdict["database connections first → last"].split(" → ")
    assert int(last) <= int(first) + 2, verdict
    assert verdict["requests"].get("retrain") == 1 and verdict["requests"]["prediction"] > 60, verdict
    assert (ARTIFACTS / "soak.png").stat().st_size > 10_000
