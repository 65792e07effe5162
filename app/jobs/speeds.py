"""The travel-times job: a network's stored timed trips → matched again (every piece, with where each fix
lies) → traversal times of whole segments → a ``models.timing.TravelTimes`` stored as a new active row.

Before the final fit on every trip, the same fit on the oldest ``1 − holdout_share`` of trips is scored on
the newest ones (a split by time, as the service would be used): the median absolute error of each held-out
trip's time over its whole segments, against the posted speeds and against one learned factor on them (the
trivial rows), and how often the 10–90 % interval covers the true time.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from app.db import queries
from app.db.engine import transaction
from app.io.artifacts import encode_travel_times, load_network
from app.matching import match_traces
from models.errors import ProcabError
from models.matching.trace import Trace
from models.network.features import travel_time_s
from models.network.roads import RoadNetwork
from models.timing.bands import TimeBands
from models.timing.model import fit_travel_times
from models.timing.traversals import Traversals, plausible, trace_traversals


class TravelTimesError(ProcabError):
    """No timed trips to learn from, or a bad parameter."""


def observed_traversals(
    network: RoadNetwork, traces: list[Trace], *, workers: int | None, progress: Callable[[float, str], None]
) -> Traversals:
    """Every traversal of a whole segment in the traces (numbered by their order), plausible ones only."""
    from models.matching.candidates import SegmentGeometryIndex

    index = SegmentGeometryIndex(network)
    parts = []
    for k, result in enumerate(match_traces(network, traces, workers=workers)):
        trace = traces[k]
        xy = index.to_xy(trace.points[:, :2])
        pieces = [(piece.segments, piece.point_indices) for piece in result.pieces]
        parts.append(
            trace_traversals(
                network.length_m, xy, trace.points[:, 2], pieces, result.point_segment, result.point_offset, trip=k
            )
        )
        if (k + 1) % 200 == 0 or k + 1 == len(traces):
            progress(0.7 * (k + 1) / len(traces), f"matching and timing ({k + 1}/{len(traces)} trips)")
    found = Traversals.concatenate(parts)
    return found.subset(plausible(found, network.length_m))


def holdout_metrics(
    network: RoadNetwork, traversals: Traversals, bands: TimeBands, *, share: float, seed: int
) -> dict[str, Any]:
    """Fit on the oldest trips, score each of the newest ``share`` on its whole segments (module docstring)."""
    trips = np.unique(traversals.trip)
    if trips.shape[0] < 10:
        return {"held_out_trips": 0}
    cut = trips[int(np.floor((1.0 - share) * trips.shape[0]))]
    train, test = traversals.trip < cut, traversals.trip >= cut
    model = fit_travel_times(network, traversals.subset(train), bands, rng=np.random.default_rng(seed))
    posted = travel_time_s(network)
    factor = traversals.duration_s[train].sum() / posted[traversals.segment[train]].sum()
    band = bands.of(traversals.entered_at)
    errors: dict[str, list[float]] = {"learned": [], "posted": [], "posted_x_factor": []}
    covered = []
    for trip in np.unique(traversals.trip[test]):
        sel = traversals.trip == trip
        observed = float(traversals.duration_s[sel].sum())
        mean, var = model.segment_moments(int(band[sel][0]))
        segs = traversals.segment[sel]
        total, (low, high) = model.route(mean[segs], var[segs])
        errors["learned"].append(abs(total - observed))
        errors["posted"].append(abs(float(posted[segs].sum()) - observed))
        errors["posted_x_factor"].append(abs(float(posted[segs].sum()) * factor - observed))
        covered.append(low <= observed <= high)
    medians = {name: round(float(np.median(values)), 1) for name, values in errors.items()}
    return {
        "held_out_trips": len(covered),
        "median_abs_error_s": medians,
        "error_ratio_to_posted": round(medians["learned"] / max(medians["posted"], 1e-9), 3),
        "interval_10_90_coverage": round(float(np.mean(covered)), 3),
        "posted_factor": round(float(factor), 3),
    }


def build_travel_times(
    factory: sessionmaker[Session],
    data_dir: Path,
    network_name: str,
    *,
    timezone: str,
    workers: int | None = None,
    holdout_share: float = 0.2,
    seed: int = 0,
    progress: Callable[[float, str], None] = lambda fraction, message: None,
) -> dict[str, Any]:
    """Learn the network's travel times from its stored timed trips and activate them; returns the metrics."""
    if not 0.0 < holdout_share < 1.0:
        raise TravelTimesError(f"holdout share must lie strictly between 0 and 1, got {holdout_share}")
    bands = TimeBands(timezone)
    with transaction(factory) as session:
        row = queries.get_network(session, name=network_name)
        network_id, version = row.id, row.version
        stored = queries.stored_traces(session, network_id=network_id)
    traces = [Trace(str(trip_id), np.array(points, dtype=np.float64)) for trip_id, points in stored]  # None → NaN
    traces = [t for t in traces if t.n_points >= 3 and np.isfinite(t.points[:, 2]).all()]
    if not traces:
        raise TravelTimesError(f"network {network_name!r} has no stored trips with timed points to learn from")
    progress(0.0, f"matching and timing (0/{len(traces)} trips)")
    network = load_network(data_dir, network_name, version).network
    traversals = observed_traversals(network, traces, workers=workers, progress=progress)
    if traversals.n == 0:
        raise TravelTimesError("no trip crosses a whole segment: nothing to learn travel times from")
    progress(0.7, "held-out check (fit on the oldest trips, scored on the newest)")
    metrics = holdout_metrics(network, traversals, bands, share=holdout_share, seed=seed)
    progress(0.85, "fitting on every trip")
    model = fit_travel_times(network, traversals, bands, rng=np.random.default_rng(seed))
    metrics |= {
        "trips": len(traces),
        "traversals": traversals.n,
        "segments_seen": int((model.profile.traversals > 0).sum()),
        "trip_pace_tau2": round(model.moments.tau2, 4),
        "bands": dict(
            zip(
                bands.names, np.bincount(bands.of(traversals.entered_at), minlength=bands.n_bands).tolist(), strict=True
            )
        ),
    }
    with transaction(factory) as session:
        stored_row = queries.store_travel_times(
            session,
            network_id=network_id,
            timezone=timezone,
            hour_edges=list(bands.hour_edges),
            model=encode_travel_times(model),
            metrics=metrics,
        )
        metrics["id"] = stored_row.id
    progress(1.0, "stored")
    return metrics
