"""How much of the destination error is the trip's unknown progress: ``python -m benchmarks.progress_bound
[--city porto|sf]``.

``procab evaluate`` scores a destination guess at 10 %, 20 %, … 90 % of each test trip; a live trip never knows
which of these it is at. This runs the evaluation's time split (the population's MaxEnt posterior and the served
guess pulled by trip progress, ``models.maxent.progress``), keeps every scored posterior, and compares per
fraction, as the mean error over the current position's ("here"):

- the posterior's geometric median, and the served guess (pulled toward the car by q(driven length));
- a pull fitted to the test trips themselves from what a live trip knows — driven length and the median's
  distance from the car (two halves of the test trips, each scored with the pull fitted on the other);
- the bound of a guess *told the fraction*: the best constant pull toward the car at each fraction, on the
  test trips themselves (an oracle: no served answer can know it);
- calibration of the served guess: the posterior's mass within 300 m and 1 km of it against the share of
  trips that end there, raw and after Platt scaling on driven length and q (cross-fitted on the two halves).
"""

from __future__ import annotations

import argparse
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

import app.evaluation.run as evaluation_run
from app.evaluation import EvaluationConfig, evaluate, trips_from_traces
from app.io.osm import read_osm
from app.io.traces import KIND_TAG, PIECE, read_traces
from benchmarks.common import report, shared_data
from models.evaluation.predictors import ProgressAwareDestinations
from models.maxent.destinations import SegmentIndex, point_estimate
from models.maxent.graph import TurnGraph
from models.maxent.progress import pulled_guess
from models.network.features import turn_features

CITIES = {
    "porto": ("porto/porto.osm.pbf", "porto/trips_2013-07-01.csv", "porto", "CALL_TYPE", "Europe/Lisbon"),
    "sf": ("sf/sf_mission.osm.gz", "sf/cabspotting_trips_2008-05-17_06-02.csv.gz", "csv", None, "America/Los_Angeles"),
}
RADII_M = (300.0, 1000.0)


class _Recorded(ProgressAwareDestinations):
    """The served model, keeping (car segment, driven metres, posterior) of every scored prefix."""

    cases: ClassVar[list[tuple[int, float, tuple[NDArray[np.int64], NDArray[np.float64]]]]] = []

    def for_trip(self, origin: int, user: Any, group: Any) -> Any:
        trip = super().for_trip(origin, user, group)
        served = trip.best_point

        def best_point(path: NDArray[np.int64], posterior: NDArray[np.float64]) -> NDArray[np.float64]:
            keep = np.flatnonzero(posterior > 1e-9)
            _Recorded.cases.append((int(path[-1]), float(trip.length_m[path].sum()), (keep, posterior[keep])))
            return served(path, posterior)

        trip.best_point = best_point  # type: ignore[method-assign]
        return trip


def _capture(city: str) -> dict[str, Any] | None:
    osm_name, trips_name, fmt, group_by, timezone = CITIES[city]
    osm, trips = shared_data(osm_name), shared_data(trips_name)
    if osm is None or trips is None:
        return None
    _Recorded.cases.clear()
    network, _ = read_osm(osm)
    graph = TurnGraph(network, turn_features(network))
    traces = [t for t in read_traces(trips, fmt).traces if t.tags.get(KIND_TAG) != PIECE]
    found, _ = trips_from_traces(network, traces, group_by=group_by, workers=2)
    tested: dict[str, Any] = {}
    score = evaluation_run.score_destinations

    def scoring(graph: TurnGraph, index: SegmentIndex, model: Any, test: Any, **options: Any) -> Any:
        if isinstance(model, _Recorded):
            tested["paths"], tested["ending"] = list(test.paths), model.ending_
        return score(graph, index, model, test, **options)

    patched = {"ProgressAwareDestinations": _Recorded, "score_destinations": scoring}
    kept = {name: getattr(evaluation_run, name) for name in patched}
    for name, value in patched.items():  # the evaluation builds and scores the served model through these
        setattr(evaluation_run, name, value)
    try:
        config = EvaluationConfig(models=("maxent", "maxent-progress"), signal_min_trips=0, timezone=timezone)
        evaluate(graph, found, config, say=lambda message: None)
    finally:
        for name, value in kept.items():
            setattr(evaluation_run, name, value)
    return {"network": network, "index": SegmentIndex(network), "cases": _Recorded.cases, **tested}


def _ratios(error: NDArray[np.float64], here: NDArray[np.float64], fraction: NDArray[np.int64]) -> list[float]:
    return [float(error[fraction == f].mean() / here[fraction == f].mean()) for f in range(int(fraction.max()) + 1)]


def _cross_fitted_logistic(
    x: NDArray[np.float64], hit: NDArray[np.float64], halves: NDArray[np.bool_]
) -> NDArray[np.float64]:
    """(n,) P(hit | x) by a logistic regression on (n, k) ``x``, each half scored by the fit on the other."""
    out = np.empty(x.shape[0])
    for train in (halves, ~halves):

        def loss(w: NDArray[np.float64], train: NDArray[np.bool_] = train) -> float:
            s = x[train] @ w
            return float(np.mean(np.logaddexp(0.0, s) - hit[train] * s) + 1e-3 * w @ w)

        w = minimize(loss, np.zeros(x.shape[1])).x
        out[~train] = 1.0 / (1.0 + np.exp(-(x[~train] @ w)))
    return out


def _logit(p: NDArray[np.float64]) -> NDArray[np.float64]:
    p = np.clip(p, 1e-4, 1.0 - 1e-4)
    return np.log(p / (1.0 - p))


def _row(values: list[float]) -> str:
    return " ".join(f"{v:4.2f}" for v in values)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--city", choices=sorted(CITIES), default="porto")
    args = parser.parse_args(argv)
    captured = _capture(args.city)
    if captured is None:
        print(f"\n## Trip progress ({args.city}): skipped (shared data not present)")
        return
    index, cases, paths, ending = captured["index"], captured["cases"], captured["paths"], captured["ending"]
    xy, m = index.xy, index.xy.shape[0]
    per_trip = len(cases) // len(paths)
    fraction = np.tile(np.arange(per_trip), len(paths))
    trip = np.repeat(np.arange(len(paths)), per_trip)
    car = np.array([xy[c] for c, _, _ in cases])
    driven = np.array([d for _, d, _ in cases])
    true = np.array([xy[int(p[-1])] for p in paths for _ in range(per_trip)])

    def dense(sparse: tuple[NDArray[np.int64], NDArray[np.float64]]) -> NDArray[np.float64]:
        out = np.zeros(m)
        out[sparse[0]] = sparse[1]
        return out

    median = np.array([point_estimate(xy, dense(p), cells=index.cells) for _, _, p in cases])
    q = ending.probability(driven)
    here = np.hypot(*(car - true).T)

    def pulled(share: NDArray[np.float64], mask: NDArray[np.bool_] | slice = slice(None)) -> NDArray[np.float64]:
        guess = pulled_guess(car[mask], median[mask], share)
        return np.hypot(*(guess - true[mask]).T)

    # a pull fitted to what a live trip knows, cross-fitted on two halves of the test trips
    features = np.column_stack([np.log(driven + 50.0), np.log(np.hypot(*(median - car).T) + 50.0)])
    features = np.column_stack([np.ones(len(cases)), (features - features.mean(0)) / features.std(0)])
    learned = np.empty(len(cases))
    halves = trip < len(paths) // 2
    for train in (halves, ~halves):

        def objective(w: NDArray[np.float64], train: NDArray[np.bool_] = train) -> float:
            ratios = _ratios(pulled(1.0 / (1.0 + np.exp(-(features[train] @ w))), train), here[train], fraction[train])
            return float(np.mean(ratios) + 4.0 * max(0.0, max(ratios) - 0.97))

        starts = [minimize(objective, s, method="Nelder-Mead") for s in np.random.default_rng(0).normal(0, 1, (6, 3))]
        w = min(starts, key=lambda r: r.fun).x
        learned[~train] = pulled(1.0 / (1.0 + np.exp(-(features[~train] @ w))), ~train)
    told = []
    for f in range(per_trip):
        at = fraction == f
        told.append(min(pulled(np.full(at.sum(), a), at).mean() / here[at].mean() for a in np.linspace(0, 1, 41)))
    report(
        f"Trip progress ({args.city}): mean error / the current position's, at 10 … 90 % ({len(paths)} test trips)",
        [
            ("the posterior's median", _row(_ratios(pulled(np.zeros(len(cases))), here, fraction))),
            ("served: pulled by q(driven)", _row(_ratios(pulled(q), here, fraction))),
            ("pull fitted on the test trips (halves)", _row(_ratios(learned, here, fraction))),
            ("bound: told the fraction (oracle)", _row([float(t) for t in told])),
        ],
    )
    served = pulled_guess(car, median, q)
    rows = []
    for radius in RADII_M:
        mass = np.array(
            [
                float(p[1][np.hypot(*(xy[p[0]] - g).T) < radius].sum())
                for (_, _, p), g in zip(cases, served, strict=True)
            ]
        )
        hit = (np.hypot(*(served - true).T) < radius).astype(np.float64)
        x = np.column_stack([_logit(mass), np.log(driven + 50.0), _logit(q)])
        x = np.column_stack([np.ones(len(cases)), (x - x.mean(0)) / x.std(0)])
        platt = _cross_fitted_logistic(x, hit, halves)
        for label, predicted in (("posterior mass", mass), ("Platt-scaled (halves)", platt)):
            gaps = [100.0 * (predicted[fraction == f].mean() - hit[fraction == f].mean()) for f in range(per_trip)]
            rows.append((f"within {radius:g} m: {label} − share ending there", " ".join(f"{g:+4.0f}" for g in gaps)))
    report(f"Trip progress ({args.city}): calibration of the served guess (points), at 10 … 90 %", rows)


if __name__ == "__main__":
    main()
