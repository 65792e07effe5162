"""The per-driver signal section of ``procab evaluate``: is there anything in each driver's own trips that the
population's model does not already say? (``models.evaluation.personal``.)"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Hashable, Sequence
from dataclasses import asdict
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.evaluation.personal import (
    POPULATION,
    RESIDUAL_STRENGTHS,
    THETA_STRENGTHS,
    DriverSignal,
    DriverSignalTask,
    model_names,
    paired_gain,
    summarise_signal,
)
from models.evaluation.predictors import LabelledTrips
from models.maxent.context import fit_context_weights
from models.maxent.destinations import (
    USER_TRUST_CANDIDATES,
    USER_TRUST_TRIPS,
    FittedDestinationPrior,
    SegmentIndex,
    TripEnds,
    end_log_probabilities,
)
from models.maxent.graph import TurnGraph
from models.maxent.learning import trip_data
from models.network.roads import RoadNetwork
from models.timing.bands import TimeBands

RunMany = Callable[[Sequence[Any]], list[Any]]


def driver_signal(
    graph: TurnGraph,
    population: NDArray[np.float64],
    train: LabelledTrips,
    test: LabelledTrips,
    run_many: RunMany,
    *,
    min_trips: int,
    max_drivers: int | None,
    seed: int,
    train_starts: NDArray[np.float64] | None = None,
    test_starts: NDArray[np.float64] | None = None,
    timezone: str = "UTC",
    say: Callable[[str], None] | None = None,
) -> tuple[DriverSignal, dict[str, Any]] | None:
    """The signal test over the drivers with at least ``min_trips`` training trips and a test trip (at most
    ``max_drivers`` of them, drawn with ``seed``). ``graph`` carries the population's residuals, ``population``
    is its θ; the drivers' fits run through ``run_many``. With the trips' start times (epoch s, NaN unknown) a θ
    per departure band in ``timezone`` (``models.maxent.context``, fitted on every training trip) is scored on
    the same trips. Returns the signal and what was fitted for it; None when no driver qualifies."""
    say = say or (lambda message: None)
    train_of: dict[Hashable, list[NDArray[np.int64]]] = defaultdict(list)
    test_of: dict[Hashable, list[NDArray[np.int64]]] = defaultdict(list)
    for path, user in zip(train.paths, train.users, strict=True):
        train_of[user].append(path)
    for path, user in zip(test.paths, test.users, strict=True):
        test_of[user].append(path)
    users = [u for u in train_of if len(train_of[u]) >= min_trips and test_of.get(u)]
    if max_drivers is not None and len(users) > max_drivers:
        chosen = np.random.default_rng(seed).choice(len(users), size=max_drivers, replace=False)
        users = [users[i] for i in sorted(chosen)]
    if not users:
        return None
    fitted: dict[str, Any] = {}
    context_of: dict[Hashable, tuple[tuple[str, tuple[NDArray[np.float64], ...]], ...]] = {u: () for u in users}
    if train_starts is not None and test_starts is not None and np.isfinite(train_starts).all():
        bands = TimeBands(timezone)
        say(f"per-driver signal: a θ per departure band ({bands.n_bands} bands, {timezone})")
        train_bands = bands.of(train_starts)
        weights = fit_context_weights(
            graph, trip_data(graph, train.paths), train_bands.tolist(), population,
            rng=np.random.default_rng(seed), fit_many=run_many,
        )  # fmt: skip
        name = f"time-of-day θ (strength {weights.strength:g})"
        fitted["time_of_day"] = {
            "strength": weights.strength,
            "held_out": weights.held_out,
            "bands": {name: int((train_bands == b).sum()) for b, name in enumerate(bands.names)},
        }
        test_bands: dict[Hashable, list[int]] = defaultdict(list)
        for band, user in zip(bands.of(test_starts).tolist(), test.users, strict=True):
            test_bands[user].append(band)
        context_of = {u: ((name, tuple(weights.for_label(b, population) for b in test_bands[u])),) for u in users}
    tasks = [
        DriverSignalTask(
            trip_data(graph, train_of[u]),
            trip_data(graph, test_of[u]),
            tuple(test_of[u]),
            population,
            context=context_of[u],
        )
        for u in users
    ]
    say(f"per-driver signal: fitting {len(users):,} drivers' own models")
    scores = run_many(tasks)
    context_names = [name for name, _ in context_of[users[0]]]
    names = model_names(THETA_STRENGTHS, RESIDUAL_STRENGTHS, context_names)
    counts = [len(train_of[u]) for u in users]
    return summarise_signal(users, counts, scores, names, np.random.default_rng(seed)), fitted


def dropoff_signal(
    network: RoadNetwork, train: LabelledTrips, test: LabelledTrips, users: Sequence[Hashable], *, seed: int
) -> list[dict[str, Any]]:
    """Drop-off habits: the held-out log P(g | o, driver) of the ``users``' test trips' ends under the destination
    prior (``FittedDestinationPrior``'s bandwidth and trip lengths) with their own training ends weighed at each
    of ``USER_TRUST_CANDIDATES``, paired per driver against everyone's ends alone (the first). One row per weight:
    its mean log-probability per trip and ``PairedGain``."""
    base = FittedDestinationPrior(network, SegmentIndex(network), train.paths, train.users)
    chosen = {u: j for j, u in enumerate(users)}
    held = [(int(p[0]), int(p[-1]), u) for p, u in zip(test.paths, test.users, strict=True) if u in chosen]
    train_ends = TripEnds(base.population.origins, base.ends, base.users.tolist())
    held_ends = TripEnds(
        np.array([o for o, _, _ in held], dtype=np.int64),
        np.array([g for _, g, _ in held], dtype=np.int64),
        [u for _, _, u in held],
    )
    log_p = end_log_probabilities(
        network, base.index, train_ends, held_ends, USER_TRUST_CANDIDATES, bandwidth_m=base.bandwidth_m,
        length=base.population.length,
    )  # fmt: skip
    driver = np.array([chosen[u] for _, _, u in held], dtype=np.int64)
    counts = np.bincount(driver, minlength=len(users))
    present = counts > 0
    sums = np.array([np.bincount(driver, weights=row, minlength=len(users)) for row in log_p])[:, present]
    rng = np.random.default_rng(seed)
    rows = []
    for k, trips in enumerate(USER_TRUST_CANDIDATES):
        name = "everyone's ends" if not math.isfinite(trips) else f"own ends at {trips:g} trips' worth"
        gain = paired_gain(name, sums[k] - sums[0], counts[present], rng)
        rows.append({"model": name, "trust_trips": trips if math.isfinite(trips) else None,
                     "mean_log_probability": float(sums[k].sum() / counts.sum()), "gain": asdict(gain)})  # fmt: skip
    return rows


def signal_metrics(signal: DriverSignal, dropoffs: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """The section's numbers for ``metrics.json``."""
    best = signal.best
    return {
        "drivers": best.log_likelihood.drivers,
        "trips": best.log_likelihood.trips,
        "found": signal.found,
        "best": best.model,
        "candidates": [asdict(c) for c in signal.candidates],
        "by_train_trips": signal.by_trips,
        "dropoffs": dropoffs or [],
    }


def _interval(gain: dict[str, Any], scale: float, digits: int) -> str:
    mean, low, high = (scale * gain[key] for key in ("per_trip", "low", "high"))
    return f"{mean:+.{digits}f} [{low:+.{digits}f}, {high:+.{digits}f}]"


def signal_report(data: dict[str, Any], min_trips: int) -> list[str]:
    """The report's section (Markdown lines) from ``signal_metrics``."""
    lines = [
        f"## Per-driver signal ({data['drivers']:,} drivers with ≥ {min_trips} training trips, "
        f"{data['trips']:,} of their test trips)",
        "",
        "Each driver's own model fitted on their training trips and scored on their test trips, against the "
        "population's model on the same trips: the gain in held-out log-likelihood per trip (nats) and in route "
        "match (points of the driven path), with 95 % intervals from resampling whole drivers; wins / losses: "
        "drivers whose own model explains their test trips better / worse.",
        "",
        "| Model | Log-likelihood per trip | Gain (nats) [95 %] | Wins / losses | Route match | Gain (pp) [95 %] "
        "| 90% Match |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for c in data["candidates"]:
        ll, route = c["log_likelihood"], c["route_match"]
        first = c["model"] == POPULATION
        gain = "–" if first else _interval(ll, 1.0, 3)
        record = "–" if first else f"{ll['wins']} / {ll['losses']}"
        route_gain = "–" if first else _interval(route, 100.0, 2)
        lines.append(
            f"| {c['model']} | {c['mean_log_likelihood']:.3f} | {gain} | {record} | "
            f"{100 * c['mean_route_match']:.2f}% | {route_gain} | {100 * c['share_90']:.2f}% |"
        )
    verdict = (
        f"**A per-driver signal**: {data['best']} explains the drivers' later trips better than the population "
        "with its interval above 0."
        if data["found"]
        else "**No per-driver signal**: no driver model explains the drivers' later trips better than the "
        f"population with its interval above 0 (the closest: {data['best']})."
    )
    lines += ["", verdict, ""]
    if data["by_train_trips"]:
        lines += [
            f"By training trips per driver ({data['best']}):",
            "",
            "| Training trips | Drivers | Test trips | Gain (nats) [95 %] | Route match gain (pp) [95 %] |",
            "|---|---:|---:|---:|---:|",
        ]
        for row in data["by_train_trips"]:
            lines.append(
                f"| {row['train_trips']} | {row['drivers']} | {row['trips']} | "
                f"{_interval(row['log_likelihood'], 1.0, 3)} | {_interval(row['route_match'], 100.0, 2)} |"
            )
        lines.append("")
    if data.get("dropoffs"):
        served = f"{USER_TRUST_TRIPS:g} trips' worth"
        lines += [
            "Drop-off habits: the log-probability of each test trip's end under the destination prior (before any "
            "of the trip is seen), the driver's own training ends weighed against everyone's at n / (n + k) "
            f"(the served prior: k = {served}), against everyone's ends alone:",
            "",
            "| Destination prior | Log P(end) per trip | Gain (nats) [95 %] | Wins / losses |",
            "|---|---:|---:|---:|",
        ]
        for i, row in enumerate(data["dropoffs"]):
            gain = row["gain"]
            cells = ("–", "–") if i == 0 else (_interval(gain, 1.0, 3), f"{gain['wins']} / {gain['losses']}")
            lines.append(f"| {row['model']} | {row['mean_log_probability']:.3f} | {cells[0]} | {cells[1]} |")
        lines.append("")
    return lines
