"""San Francisco's taxis through the CLI, as a user builds them: import and training times.

``python -m benchmarks.sf [--pieces]`` (needs the shared data)

- ``procab trips import`` of every fix in the map's box (``--format cabspotting``: 1.66M fixes cut into whole
  trips and pieces that leave the map), in seconds and matched points per second, against the baseline of the
  same run: the shared file of whole trips in procab's plain CSV (``--format csv``).
- ``procab train`` on the whole trips: seconds in all, the population stage's seconds and the per-user stage's
  drivers per second (from the job's progress lines, timed as they arrive). ``--pieces`` trains the second data
  directory too (whole trips and pieces).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import REPO, report, shared_data

TRIPS = "sf/cabspotting_trips_2008-05-17_06-02.csv.gz"
FIXES = "sf/cabspotting_fixes_2008-05-17_06-02.csv.gz"
MAP = "sf/sf_mission.osm.gz"
_SPEED = re.compile(r"speed\s+([\d,]+) points in ([\d.]+) s")


def _procab(data_dir: Path, *args: str) -> tuple[float, list[tuple[float, str]]]:
    """Run ``procab --data-dir DATA_DIR ARGS…``; its wall time and every output line with the second it came."""
    command = [str(Path(sys.executable).with_name("procab")), "--data-dir", str(data_dir), *args]
    started = time.perf_counter()
    lines: list[tuple[float, str]] = []
    with subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO, env=os.environ.copy()
    ) as process:
        assert process.stdout is not None
        for line in process.stdout:
            lines.append((time.perf_counter() - started, line.rstrip()))
    elapsed = time.perf_counter() - started
    if process.returncode != 0:
        raise SystemExit(f"procab {' '.join(args)} failed:\n" + "\n".join(text for _, text in lines[-20:]))
    return elapsed, lines


def _import(data_dir: Path, path: Path, fmt: str) -> tuple[float, float, str]:
    """Seconds, matched points per second (procab's own count) and the stored-trips line of one import."""
    seconds, lines = _procab(data_dir, "trips", "import", str(path), "--network", "sf", "--format", fmt)
    speed = next(_SPEED.search(text) for _, text in lines if _SPEED.search(text))
    assert speed is not None
    points = float(speed.group(1).replace(",", ""))
    stored = next(text for _, text in lines if text.startswith("stored"))
    pieces = next((text for _, text in lines if text.startswith("pieces")), "")
    return seconds, points / float(speed.group(2)), f"{stored.removeprefix('stored').strip()} {pieces}".strip()


def _train(data_dir: Path) -> list[tuple[str, str]]:
    seconds, lines = _procab(data_dir, "train", "--network", "sf")

    def first(pattern: str) -> tuple[float, str] | None:
        return next(((t, text) for t, text in lines if re.search(pattern, text)), None)

    users = first(r"users: fitting ([\d,]+) users")
    scoring = first(r"scoring held-out trips")
    groups = first(r"groups: |users: ")  # the population stage ends where the groups (or users) begin
    rows = [("procab train", f"{seconds:.1f} s")]
    if groups is not None:
        rows.append(("  population stage (θ and residuals)", f"{groups[0]:.1f} s"))
    if users is not None and scoring is not None:
        match = re.search(r"users: fitting ([\d,]+) users", users[1])
        assert match is not None
        count = int(match.group(1).replace(",", ""))
        rows.append(("  per-user stage", f"{count:,} drivers in {scoring[0] - users[0]:.1f} s = "
                     f"{count / max(scoring[0] - users[0], 1e-9):,.0f} drivers/s"))  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pieces", action="store_true", help="also train on the whole trips and the pieces")
    args = parser.parse_args(argv)
    trips, fixes, osm = shared_data(TRIPS), shared_data(FIXES), shared_data(MAP)
    if trips is None or fixes is None or osm is None:
        print("skipped: the San Francisco files of ../shared/data/sf are not here")
        return
    with tempfile.TemporaryDirectory(prefix="procab-sf-") as tmp:
        whole, every = Path(tmp) / "whole", Path(tmp) / "every"
        for data_dir in (whole, every):
            _procab(data_dir, "network", "import", str(osm), "--name", "sf")
        base_s, base_rate, base_stored = _import(whole, trips, "csv")
        fixes_s, fixes_rate, fixes_stored = _import(every, fixes, "cabspotting")
        report(
            "trips import (San Francisco)",
            [
                ("baseline: whole trips, plain CSV", f"{base_s:.1f} s, {base_rate:,.0f} points/s ({base_stored})"),
                ("every fix, --format cabspotting", f"{fixes_s:.1f} s, {fixes_rate:,.0f} points/s ({fixes_stored})"),
                ("points/s against the baseline", f"{fixes_rate / base_rate:.2f}×"),
            ],
        )
        report("procab train (whole trips)", _train(whole))
        if args.pieces:
            report("procab train (whole trips and pieces)", _train(every))


if __name__ == "__main__":
    main()
