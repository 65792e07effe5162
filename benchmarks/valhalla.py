"""procab's map matching beside Valhalla's (Meili) on the shared taxi trips: speed and agreement.

``python -m benchmarks.valhalla --valhalla-python VENV/bin/python [--city porto|sf] [--trips N]``

``--city sf``: San Francisco's occupied Cabspotting trips on the Mission/Potrero map, a fix a minute (Porto's are
15 s apart): the sparse case. The map is OSM XML; Valhalla's tile builder reads PBF, so it is converted first
(pyosmium).

Valhalla is a peer, never a dependency of procab: it runs in a venv of its own (``python -m venv VENV &&
VENV/bin/pip install pyvalhalla-weekly``), called as a subprocess that reads the traces as JSON and answers
each one's matched shape. Its tiles are built from the same ``porto.osm.pbf`` by the venv's
``valhalla_build_tiles`` (a few seconds; ``--tiles DIR`` keeps them). Both match the same traces (one thread
each, in process, the time of the matching calls alone; the two take turns, ``--repeat`` runs each, medians):
Valhalla's ``trace_attributes`` with ``shape_match=map_snap`` and timestamps, default settings; procab's
``MapMatcher.match`` with every piece.

Agreement is the share of length in common: both matched lines sampled every 5 m, a sample "in common" when it
lies within 15 m of the other line, (common samples of both) / (samples of both). Reported per trace (median)
and pooled over all traces (length-weighted), over all traces and over those both matched point for point
(procab: no point off the map; Valhalla: no unmatched point) — where a trace leaves the roads of the extract,
each matcher guesses how it got back — with the trivial reference of how far the raw GPS polyline itself
agrees with each (what matching adds over drawing the trace). Traces where two consecutive fixes lie farther
apart than 50 m/s allow (GPS glitches: ~8 % of the shared trips jump ~6 km for a fix or two and come back) are
reported apart: there procab drops the glitch as outliers while Valhalla drives to it and back.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from benchmarks.common import report, shared_data
from models.matching.trace import Trace

STEP_M = 5.0
NEAR_M = 15.0
#: a glitch is at most this many fixes; a matched line farther than DETOUR_M from every other fix of its
#: trace is a drive to the glitch (reported apart: neither matcher's road there was driven)
GLITCH_FIXES = 3
DETOUR_M = 300.0

#: the Valhalla side, run by the other venv's python: traces (JSON [[lon, lat, t], …] per trace) on stdin
VALHALLA_SIDE = """
import json, sys, time
from valhalla import Actor
actor = Actor(sys.argv[1])
traces = json.load(sys.stdin)
shapes, unmatched, failed = [], [], 0
started = time.perf_counter()
for points in traces:
    request = {"shape": [{"lon": x, "lat": y, "time": t} for x, y, t in points], "costing": "auto",
               "shape_match": "map_snap", "use_timestamps": True,
               "filters": {"attributes": ["shape", "matched.type"], "action": "include"}}
    try:
        answer = actor.trace_attributes(request)
        shapes.append(answer.get("shape"))
        unmatched.append(sum(p.get("type") == "unmatched" for p in answer.get("matched_points", [])))
    except Exception:
        shapes.append(None)
        unmatched.append(len(points))
        failed += 1
json.dump({"shapes": shapes, "unmatched": unmatched, "seconds": time.perf_counter() - started, "failed": failed},
          sys.stdout)
"""


def decode_polyline6(encoded: str) -> NDArray[np.float64]:
    """(n, 2) [lon, lat] from Google's encoded polyline with 6 decimals (Valhalla's shape encoding)."""
    values, current, shift = [], 0, 0
    for char in encoded:
        byte = ord(char) - 63
        current |= (byte & 0x1F) << shift
        shift += 5
        if byte < 0x20:
            values.append(~(current >> 1) if current & 1 else current >> 1)
            current, shift = 0, 0
    pairs = np.cumsum(np.array(values, dtype=np.float64).reshape(-1, 2), axis=0) / 1e6  # (lat, lon)
    return pairs[:, ::-1]


def _samples(xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """Points every ``STEP_M`` along a polyline (m, 2) in metres."""
    if xy.shape[0] < 2:
        return xy
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    along = np.concatenate([[0.0], np.cumsum(step)])
    at = np.arange(0.0, along[-1] + 1e-9, STEP_M)
    return np.column_stack([np.interp(at, along, xy[:, 0]), np.interp(at, along, xy[:, 1])])


def _common(
    a: list[NDArray[np.float64]], b: list[NDArray[np.float64]], near: NDArray[np.float64] | None = None
) -> tuple[int, int]:
    """(samples of both in common, samples of both) for two matched results, each a list of polylines; with
    ``near`` (k, 2), only the samples within ``DETOUR_M`` of one of those points count."""
    sa = [_samples(line) for line in a if line.shape[0] >= 2]
    sb = [_samples(line) for line in b if line.shape[0] >= 2]
    pa = np.concatenate(sa) if sa else np.zeros((0, 2))
    pb = np.concatenate(sb) if sb else np.zeros((0, 2))
    if near is not None and near.shape[0]:
        fixes = cKDTree(near)
        pa = pa[fixes.query(pa, distance_upper_bound=DETOUR_M)[0] <= DETOUR_M] if pa.shape[0] else pa
        pb = pb[fixes.query(pb, distance_upper_bound=DETOUR_M)[0] <= DETOUR_M] if pb.shape[0] else pb
    if pa.shape[0] == 0 or pb.shape[0] == 0:
        return 0, pa.shape[0] + pb.shape[0]
    near_a = cKDTree(pb).query(pa, distance_upper_bound=NEAR_M + STEP_M / 2)[0] <= NEAR_M + STEP_M / 2
    near_b = cKDTree(pa).query(pb, distance_upper_bound=NEAR_M + STEP_M / 2)[0] <= NEAR_M + STEP_M / 2
    return int(near_a.sum() + near_b.sum()), pa.shape[0] + pb.shape[0]


def _too_fast(trace: Trace) -> NDArray[np.bool_]:
    """(n − 1,) whether each step between consecutive fixes is longer than a car drives in its time (50 m/s)."""
    from models.network.geo import haversine_m

    p = trace.points
    step = haversine_m(p[:-1, 0], p[:-1, 1], p[1:, 0], p[1:, 1])
    return step > 50.0 * np.maximum(np.diff(p[:, 2]), 1.0)


def _jumps(trace: Trace) -> bool:
    """Whether two consecutive fixes lie farther apart than a car drives in the time between."""
    return bool(_too_fast(trace).any())


def _glitch_fixes(trace: Trace) -> NDArray[np.bool_]:
    """(n,) the fixes of glitches: up to ``GLITCH_FIXES`` in a row that the trace jumps to and back from
    (a step too fast out of them and one back), judged on the raw fixes alone, not by either matcher."""
    fast = _too_fast(trace)
    glitch = np.zeros(trace.n_points, dtype=bool)
    for i in np.nonzero(fast)[0]:
        back = [j for j in range(i + 1, min(i + 1 + GLITCH_FIXES, fast.shape[0])) if fast[j]]
        if back:
            glitch[i + 1 : back[0] + 1] = True
    return glitch


def _length(lines: list[NDArray[np.float64]]) -> float:
    return float(sum(np.linalg.norm(np.diff(line, axis=0), axis=1).sum() for line in lines if line.shape[0] >= 2))


def _median(rows: list[tuple[bool, int, int, float, float]], jumps: bool) -> float:
    shares = [c / n for j, c, n, _, _ in rows if j == jumps and n]
    return float(np.median(shares)) if shares else float("nan")


def _pooled(rows: list[tuple[bool, int, int, float, float]], jumps: bool) -> float:
    return sum(c for j, c, *_ in rows if j == jumps) / max(sum(n for j, _, n, *_ in rows if j == jumps), 1)


#: per city: the map, the trips, their reader's format and how far apart the fixes are
CITIES = {
    "porto": ("porto/porto.osm.pbf", "porto/trips_2013-07-01.csv", "porto", "15 s"),
    "sf": ("sf/sf_mission.osm.gz", "sf/cabspotting_trips_2008-05-17_06-02.csv.gz", "csv", "60 s"),
}


def _as_pbf(osm: Path, folder: Path) -> Path:
    """The map as PBF (what ``valhalla_build_tiles`` reads): the file itself, or an OSM XML file rewritten."""
    if osm.name.endswith(".pbf"):
        return osm
    import osmium

    out = folder / "map.osm.pbf"
    with osmium.SimpleWriter(str(out)) as writer:
        for entity in osmium.FileProcessor(str(osm)):
            writer.add(entity)
    return out


def run(
    valhalla_python: Path,
    trips: int,
    tiles: Path | None,
    components: str = "strong",
    repeat: int = 3,
    city: str = "porto",
) -> None:
    from app.io.osm import read_osm
    from app.io.traces import read_traces
    from models.evaluation.drivers import path_polyline
    from models.matching.hmm import MapMatcher
    from models.network.geo import LocalProjection

    map_file, trips_file, fmt, interval = CITIES[city]
    osm, csv = shared_data(map_file), shared_data(trips_file)
    assert osm is not None and csv is not None, f"needs ../shared/data/{map_file.split('/')[0]}"
    traces = [t for t in read_traces(csv, fmt).traces if t.n_points >= 2][:trips]
    points = int(sum(t.n_points for t in traces))

    with tempfile.TemporaryDirectory(prefix="procab-valhalla-") as tmp:
        tile_dir = tiles or Path(tmp) / "tiles"
        tile_dir.mkdir(parents=True, exist_ok=True)
        bin_dir = valhalla_python.parent
        env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}"}
        config = Path(tmp) / "valhalla.json"
        make_config = (
            "import json, sys; from valhalla import get_config; "
            "c = get_config(tile_extract='', tile_dir=sys.argv[1]); c['mjolnir']['logging']['type'] = ''; "
            "json.dump(c, open(sys.argv[2], 'w'))"
        )
        subprocess.run([str(valhalla_python), "-c", make_config, str(tile_dir), str(config)], check=True, env=env)
        started = time.perf_counter()
        if not any(tile_dir.iterdir()) or tiles is None:
            subprocess.run(
                ["valhalla_build_tiles", "-c", str(config), str(_as_pbf(osm, Path(tmp)))],
                check=True,
                env=env,
                capture_output=True,
            )
        built = time.perf_counter() - started
        payload = json.dumps([t.points.tolist() for t in traces])
        network, _ = read_osm(osm, components=components)
        matcher = MapMatcher(network)
        matcher.match(traces[0])  # compiled
        # Runs alternate between the two (the machine is shared: its speed drifts within minutes).
        valhalla_runs, procab_runs = [], []
        for _ in range(repeat):
            answer = subprocess.run(
                [str(valhalla_python), "-c", VALHALLA_SIDE, str(config)],
                input=payload,
                capture_output=True,
                text=True,
                check=True,
                env=env,
            )
            valhalla = json.loads(answer.stdout)
            valhalla_runs.append(float(valhalla["seconds"]))
            started = time.perf_counter()
            results = [matcher.match(trace) for trace in traces]
            procab_runs.append(time.perf_counter() - started)
    valhalla_seconds, procab_seconds = float(np.median(valhalla_runs)), float(np.median(procab_runs))
    ratios = np.array(valhalla_runs) / np.array(procab_runs)

    projection = LocalProjection(*(float(v) for v in network.geometry_lonlat.mean(axis=0)))
    per_trace, pooled_common, pooled_total, on_map, glitched, detours_out = [], 0, 0, [], [], []
    raw_agreement: dict[str, list[int]] = {"procab": [0, 0], "valhalla": [0, 0]}
    for trace, result, shape, unmatched in zip(traces, results, valhalla["shapes"], valhalla["unmatched"], strict=True):
        if shape is None or not result.pieces:
            continue
        ours = [projection.to_xy(path_polyline(network, piece.segments)) for piece in result.pieces]
        theirs = [projection.to_xy(decode_polyline6(shape))]
        common, total = _common(ours, theirs)
        per_trace.append(common / total if total else np.nan)
        on_map.append((result.off_map == 0 and unmatched == 0, common, total))
        glitched.append((_jumps(trace), common, total, _length(ours), _length(theirs)))
        good = ~_glitch_fixes(trace)
        if good.all():
            detours_out.append((common, total))
        else:
            detours_out.append(_common(ours, theirs, projection.to_xy(trace.points[good, :2])))
        pooled_common += common
        pooled_total += total
        raw = [projection.to_xy(trace.points[:, :2])]
        for name, lines in (("procab", ours), ("valhalla", theirs)):
            c, n = _common(lines, raw)
            raw_agreement[name][0] += c
            raw_agreement[name][1] += n
    agreement = np.array(per_trace)
    inside = np.array([c / n for k, c, n in on_map if k and n]) if any(k for k, _, _ in on_map) else np.array([np.nan])
    report(
        f"Map matching beside Valhalla on {len(traces):,} {city} trips ({points:,} points, {interval} apart; procab "
        f"keeps the {components} part of the network)",
        [
            (
                f"procab (every piece), points/s, median of {repeat}",
                f"{points / procab_seconds:,.0f}  ({procab_seconds:.1f} s)",
            ),
            (
                f"Valhalla trace_attributes, points/s, median of {repeat}",
                f"{points / valhalla_seconds:,.0f}  ({valhalla_seconds:.1f} s)",
            ),
            (
                "ratio procab / Valhalla (median of runs, range)",
                f"{np.median(ratios):.1f}×  ({ratios.min():.1f}–{ratios.max():.1f})",
            ),
            (
                "Valhalla failures (no match)",
                f"{valhalla['failed']}; procab with no piece: {sum(not r.pieces for r in results)}",
            ),
            ("agreement, length in common: median", f"{np.nanmedian(agreement):.3f} over {agreement.shape[0]} traces"),
            ("agreement, pooled", f"{pooled_common / max(pooled_total, 1):.3f}"),
            ("  share of traces ≥ 0.95", f"{np.mean(agreement >= 0.95):.3f}"),
            (
                "  traces both matched point for point",
                f"{sum(k for k, _, _ in on_map)}: median {np.nanmedian(inside):.3f}, pooled "
                f"{sum(c for k, c, _ in on_map if k) / max(sum(n for k, _, n in on_map if k), 1):.3f}",
            ),
            (
                "  traces with no jump a car cannot make",
                f"{sum(not j for j, *_ in glitched)}: median {_median(glitched, False):.3f}, pooled "
                f"{_pooled(glitched, False):.3f}",
            ),
            (
                "  traces with such a jump (a GPS glitch)",
                f"{sum(j for j, *_ in glitched)}: median {_median(glitched, True):.3f}, pooled "
                f"{_pooled(glitched, True):.3f}; matched length Valhalla / procab "
                f"{sum(v for j, *_, v in glitched if j) / max(sum(o for j, *_, o, _ in glitched if j), 1):.2f}",
            ),
            (
                "  all traces, drives to a glitch left out",
                f"median {np.median([c / n for c, n in detours_out if n]):.3f}, pooled "
                f"{sum(c for c, _ in detours_out) / max(sum(n for _, n in detours_out), 1):.3f} (matched lines "
                f"farther than {DETOUR_M:.0f} m from every fix but the glitch's)",
            ),
            (
                "reference: raw GPS line against each",
                f"procab {raw_agreement['procab'][0] / max(raw_agreement['procab'][1], 1):.3f}, "
                f"Valhalla {raw_agreement['valhalla'][0] / max(raw_agreement['valhalla'][1], 1):.3f}",
            ),
            (
                "procab: traces matched in one piece / share of fixes on the map",
                f"{np.mean([r.breaks == 0 for r in results if r.pieces]):.3f} / "
                f"{1 - sum(r.off_map for r in results) / max(points, 1):.3f}",
            ),
            ("Valhalla tiles built", f"{built:.1f} s"),
        ],
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--valhalla-python", type=Path, required=True, help="python of a venv with pyvalhalla-weekly")
    parser.add_argument("--city", choices=sorted(CITIES), default="porto", help="whose shared trips and map")
    parser.add_argument("--trips", type=int, default=1000)
    parser.add_argument("--tiles", type=Path, help="keep Valhalla's tiles in this directory (built when empty)")
    parser.add_argument(
        "--keep-components",
        default="weak",
        help="procab's network: strong, weak or all (weak, the default here: Valhalla keeps every road, and the "
        "strong part of the Porto extract lacks one-way roads cut at its edge that trips drive)",
    )
    parser.add_argument("--repeat", type=int, default=3, help="timed runs of each, alternating (medians reported)")
    args = parser.parse_args(argv)
    run(args.valhalla_python, args.trips, args.tiles, args.keep_components, args.repeat, args.city)


if __name__ == "__main__":
    main()
