"""``procab evaluate``'s run: every model trained on the training trips and scored on the test trips (routes,
destinations, durations, the per-driver signal)."""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Hashable, Iterable, Sequence
from contextlib import ExitStack
from dataclasses import asdict
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.evaluation.common import (
    CALIBRATION_TRIPS,
    Evaluation,
    EvaluationConfig,
    EvaluationError,
    EvaluationTrip,
    OnProgress,
    Say,
)
from app.evaluation.data import labelled, split_trips
from app.evaluation.personal import driver_signal, dropoff_signal
from app.jobs.executors import Executor, LocalExecutor
from models.evaluation.baselines import (
    BoltzmannActions,
    FixedCostRoutes,
    MarkovDestinations,
    MarkovRoutes,
    MaxMarginPlanning,
    Predestination,
)
from models.evaluation.ecml import PeersMissingError, WinnerMLP
from models.evaluation.predictors import (
    DestinationPredictor,
    LabelledTrips,
    MaxEntAttributes,
    MaxEntDestinations,
    MaxEntPerUser,
    MaxEntPopulation,
    MaxEntTypes,
    ProgressAwareDestinations,
    RoutePredictor,
    WeightsPredictor,
)
from models.evaluation.scores import score_destinations, score_routes
from models.evaluation.trivial import CurrentPosition, DeadReckoning
from models.matching.cleaning import clean_path
from models.maxent.destinations import SegmentIndex
from models.maxent.graph import TurnGraph
from models.maxent.hierarchy import FitMany
from models.network.features import travel_time_s
from models.timing.bands import TimeBands
from models.timing.model import fit_travel_times
from models.timing.scoring import (
    Calibration,
    CasePrediction,
    DurationCase,
    DurationScores,
    cut_trip,
    predict_case,
    record,
)
from models.timing.traversals import Traversals


class _Steps:
    """Progress as the share of stages done (made exact once the models are known), or plain lines."""

    def __init__(self, say: Say | None, on_progress: OnProgress | None) -> None:
        self.done, self.total = 0, 20
        self.on_progress, self._say = on_progress, say or (lambda message: None)

    def say(self, message: str) -> None:
        if self.on_progress is None:
            self._say(message)
            return
        if not message.startswith("  "):  # every stage but a fit's own lines is a step
            self.done += 1
        self.on_progress(min(self.done / self.total, 1.0), message.strip())

    def expect(self, more: int) -> None:
        """``more`` steps remain."""
        self.total = self.done + more

    def throttled(self, label: str) -> Callable[[str], None]:
        """Progress lines of one fit, a new stage at once and iterations at most every 5 s."""
        last: dict[str, Any] = {"at": 0.0, "level": ""}

        def tell(stage: str) -> None:
            now, level = time.perf_counter(), stage.split(":")[0] if ":" in stage else ""
            if level != last["level"] or now - last["at"] >= 5.0:
                last.update(at=now, level=level)
                self.say(f"  {label}: {stage}")

        return tell


class _Run:
    """One evaluation's state, shared by its stages: the split, the models and the result."""

    def __init__(
        self,
        graph: TurnGraph,
        trips: Sequence[EvaluationTrip],
        config: EvaluationConfig,
        steps: _Steps,
        executor: Executor,
        stack: ExitStack,
    ) -> None:
        self.graph, self.trips, self.config, self.steps = graph, trips, config, steps
        self.executor, self.stack = executor, stack
        self.chosen = set(config.models)
        self.destination_models: list[DestinationPredictor] = []
        self._bound: dict[int, FitMany] = {}
        self.train_index, self.test_index = split_trips(trips, config.split, config.seed, config.test_share)
        train, test = labelled(trips, self.train_index), labelled(trips, self.test_index)
        if config.clean:  # every model learns from training paths without matching spurs; test paths stay as matched
            cleaned = [clean_path(graph.network, p) for p in train.paths]
            train = LabelledTrips(cleaned, train.users, train.groups, train.starts)
        self.train, self.test = train, test

    def start(self, meta: dict[str, Any] | None) -> Evaluation:
        """The result with the split's description."""
        train, test, graph = self.train, self.test, self.graph
        per_user = Counter(train.users)
        frequent = np.array([per_user[u] >= self.config.frequent_user_trips for u in test.users], dtype=bool)
        self.result = Evaluation(
            meta={
                **(meta or {}),
                "config": asdict(self.config),
                "network": {"segments": graph.network.n_segments, "turns": graph.network.n_turns},
                "train_trips": len(train),
                "test_trips": len(test),
                "train_users": len(per_user),
                "test_users": len(set(test.users)),
                "frequent_user_test_trips": int(frequent.sum()),
            },
            frequent=frequent,
        )
        self.result.meta["periods"] = _periods(self.trips, self.train_index, self.test_index)
        self.steps.say(f"split by {self.config.split}: {len(train):,} training trips, {len(test):,} test trips")
        return self.result

    def timed(self, name: str, work: Callable[[], Any]) -> Any:
        started = time.perf_counter()
        value = work()
        self.result.seconds[name] = self.result.seconds.get(name, 0.0) + time.perf_counter() - started
        return value

    def fits_on(self, fit_graph: TurnGraph) -> FitMany:
        """The executor bound to the graph member fits run on (the population's, with its residuals)."""
        if id(fit_graph) not in self._bound:
            self._bound[id(fit_graph)] = self.stack.enter_context(self.executor.bind(fit_graph))
        return self._bound[id(fit_graph)]

    def route_models(self) -> None:
        """Every route model the run was asked for (fastest always), and the MaxEnt ones the destination
        models build on."""
        config, say = self.config, self.steps.throttled
        per_user_say = say("MaxEnt (per user)")
        self.population = MaxEntPopulation(progress=say("MaxEnt (population)"))
        self.features_only = MaxEntPopulation("MaxEnt (population, features only)", residuals=False)
        self.per_user = MaxEntPerUser(
            seed=config.seed, fit_many=self.fits_on, progress=lambda stage, _: per_user_say(stage),
            population=self.population,
        )  # fmt: skip
        sample, seed = config.baseline_trips, config.seed
        candidates: list[tuple[str, RoutePredictor]] = [
            ("fastest", FixedCostRoutes.fastest()),
            ("shortest", FixedCostRoutes.shortest()),
            *(("markov", MarkovRoutes(order, grid)) for order in (1, 2) for grid in config.markov_grids),
            ("boltzmann", BoltzmannActions(max_trips=sample, seed=seed, progress=say("Boltzmann"))),
            ("max-margin", MaxMarginPlanning(max_trips=sample, seed=seed, progress=say("max-margin"))),
            ("maxent", self.population),
            ("maxent-features", self.features_only),
            ("maxent-user", self.per_user),
        ]
        self.latent = self._latent_models()  # types and attributes: their destinations too
        candidates += self.latent
        self.routes = [model for key, model in candidates if key in self.chosen or key == "fastest"]
        self.oracle: WeightsPredictor | None = None

    def _latent_models(self) -> list[tuple[str, WeightsPredictor]]:
        config = self.config
        latent: list[tuple[str, WeightsPredictor]] = []
        if "maxent-types" in self.chosen:
            types_say = self.steps.throttled("MaxEnt (types)")
            types_model = MaxEntTypes(
                seed=config.seed, fit_many=self.fits_on, progress=lambda stage, _: types_say(stage),
                population=self.population,
            )  # fmt: skip
            latent.append(("maxent-types", types_model))
        if "maxent-attributes" in self.chosen:
            known = {t.user: t.attributes for t in self.trips if t.attributes}
            columns = sorted({name for a in known.values() for name in a})
            if not columns:
                raise EvaluationError(
                    "maxent-attributes needs drivers with attributes (planted: --population attributes)"
                )
            attributes_say = self.steps.throttled("MaxEnt (attributes)")
            attributes_model = MaxEntAttributes(
                known, columns, seed=config.seed, fit_many=self.fits_on, population=self.population,
                progress=lambda stage, _: attributes_say(stage),
            )  # fmt: skip
            latent.append(("maxent-attributes", attributes_model))
        return latent

    def score_routes(self, truth: dict[Hashable, NDArray[np.float64]] | None) -> None:
        """Fit and score every route model (with ``truth``, the oracle too)."""
        if truth is not None:
            self.oracle = WeightsPredictor("Oracle (true weights)", lambda user, group: truth[user])
            self.routes.append(self.oracle)
        self.steps.expect(2 * len(self.routes) + 1 + 9 + 1)  # fit + score each, the signal, ≤ 9 destinations
        for model in self.routes:
            self.steps.say(f"fitting {model.name}")
            self.timed(model.name, partial(model.fit, self.graph, self.train))
            self.steps.say(f"scoring {model.name} on {len(self.test):,} trips")
            self.result.routes.append(self.timed(model.name, partial(score_routes, self.graph, model, self.test)))

    def driver_signal(self) -> None:
        """The per-driver signal test and the drop-off habits, when asked for and the population is fitted."""
        config, population, say = self.config, self.population, self.steps.say
        if not (config.signal_min_trips and "maxent" in self.chosen and population.graph_ is not None):
            return
        assert population.theta_ is not None
        say(f"per-driver signal: drivers with ≥ {config.signal_min_trips} training trips")
        found = self.timed(
            "per-driver signal",
            partial(
                driver_signal, population.graph_, population.theta_, self.train, self.test,
                self.fits_on(population.graph_), min_trips=config.signal_min_trips,
                max_drivers=config.signal_drivers, seed=config.seed,
                train_starts=np.array([self.trips[i].start for i in self.train_index]),
                test_starts=np.array([self.trips[i].start for i in self.test_index]), timezone=config.timezone,
                say=say,
            ),
        )  # fmt: skip
        if found is not None:
            self.result.signal, self.result.fitted["driver_signal"] = found
            say("per-driver signal: drop-off habits in the destination prior")
            self.result.dropoffs = self.timed(
                "per-driver signal",
                partial(dropoff_signal, self.graph.network, self.train, self.test, found[0].users, seed=config.seed),
            )

    def fitted_summary(self) -> None:
        """What the population and per-user fits learned, for the report."""
        population, fitted = self.population, self.result.fitted
        theta: Sequence[float] = [] if population.theta_ is None else population.theta_.tolist()
        fitted["population_theta"] = dict(zip(self.graph.feature_names, map(float, theta), strict=False))
        residuals = None if population.graph_ is None else population.graph_.segment_rewards
        if residuals is not None:
            fitted["segment_residuals"] = {
                "segments": int(residuals.shape[0]),
                "above_0.1": int((np.abs(residuals) > 0.1).sum()),
                "max_abs": float(np.abs(residuals).max()),
            }
        choice = population.prior_choice
        if choice is not None:  # as a training run chooses and stores it for serving
            trust = choice.user_trust_trips
            fitted["destination_prior"] = {
                "bandwidth_m": choice.bandwidth_m,
                "user_trust_trips": trust if np.isfinite(trust) else None,
                "held_out": dict(choice.held_out),
            }
        progress = next((m for m in self.destination_models if isinstance(m, ProgressAwareDestinations)), None)
        if progress is not None and progress.ending_ is not None:  # as a training run chooses it for serving
            ending = progress.ending_
            fitted["trip_progress"] = {"stretch_m": ending.stretch_m, "held_out": dict(ending.held_out)}
        if self.per_user.weights_ is not None:
            fitted["user_strength"] = self.per_user.weights_.user_strength
            fitted["group_strength"] = self.per_user.weights_.group_strength

    def score_destinations(self) -> None:
        """Fit and score the trivial answers and every destination model asked for."""
        candidates: list[tuple[str, DestinationPredictor]] = [
            ("trivial", CurrentPosition()),
            ("trivial", DeadReckoning()),
            ("markov", MarkovDestinations(1)),
            ("markov", MarkovDestinations(2)),
            ("predestination", Predestination(cell_m=self.config.predestination_cell_m)),
            ("maxent", MaxEntDestinations(self.population)),
            ("maxent-features", MaxEntDestinations(self.features_only)),
            ("maxent-user", MaxEntDestinations(self.per_user)),
        ]
        candidates += [(key, MaxEntDestinations(model)) for key, model in self.latent if key in self.chosen]
        if "maxent" in self.chosen:  # the population's posterior, knowing how far the trip has come
            candidates.append(("maxent-progress", ProgressAwareDestinations(self.population)))
        if "mlp" in self.chosen:  # the ECML 2015 winner's model, a peer
            candidates.append(("mlp", WinnerMLP(timezone=self.config.timezone, seed=self.config.seed)))
        models = [model for key, model in candidates if key in self.chosen or key == "trivial"]
        if self.oracle is not None:
            models.append(MaxEntDestinations(self.oracle))
        self.destination_models = models
        self.steps.expect(len(models) + 1)  # one step per destination model, and the durations
        index = SegmentIndex(self.graph.network)
        for model in models:
            name = f"{model.name} (destinations)"
            self.steps.say(f"fitting and scoring {name}")
            try:
                self.timed(name, partial(model.fit, self.graph, self.train))
            except PeersMissingError as missing:  # an optional peer: the report says it was left out
                self.steps.say(f"skipped {model.name}: {missing}")
                self.result.meta.setdefault("skipped", []).append(f"{model.name}: {missing}")
                continue
            scoring = partial(score_destinations, self.graph, index, model, self.test, fractions=self.config.fractions)
            self.result.destinations.append(self.timed(name, scoring))

    def score_durations(self) -> None:
        """Trip durations, their destinations from the population model (features only if that is all that ran)."""
        chosen = self.chosen
        timing_model = (
            self.population if "maxent" in chosen else self.features_only if "maxent-features" in chosen else None
        )
        if timing_model is None or not any(self.trips[i].times is not None for i in self.test_index):
            return
        self.steps.say(f"fitting travel times and scoring trip durations (destinations: {timing_model.name})")
        work = partial(
            score_durations, self.graph, self.trips, self.train_index, self.test_index, timing_model, self.config
        )
        self.result.durations, self.result.fitted["travel_times"] = self.timed("trip durations", work)
        self.result.fitted["travel_times"]["destinations_from"] = timing_model.name


def evaluate(
    graph: TurnGraph,
    trips: Sequence[EvaluationTrip],
    config: EvaluationConfig,
    *,
    truth: dict[Hashable, NDArray[np.float64]] | None = None,
    executor: Executor | None = None,
    meta: dict[str, Any] | None = None,
    say: Say | None = None,
    on_progress: OnProgress | None = None,
) -> Evaluation:
    """Split, fit every model on the training trips, score the test trips. ``truth`` (planted drivers' θ)
    adds the oracle rows. Stages go to ``on_progress`` with the share of fits and scorings done when it is
    given, else to ``say``."""
    steps = _Steps(say, on_progress)
    with ExitStack() as stack:
        run = _Run(graph, trips, config, steps, executor or LocalExecutor(1), stack)
        result = run.start(meta)
        run.route_models()
        run.score_routes(truth)
        run.driver_signal()
    run.score_destinations()
    run.fitted_summary()
    run.score_durations()
    return result


def score_durations(
    graph: TurnGraph,
    trips: Sequence[EvaluationTrip],
    train_index: NDArray[np.int64],
    test_index: NDArray[np.int64],
    population: MaxEntPopulation,
    config: EvaluationConfig,
) -> tuple[dict[float, DurationScores], dict[str, Any]]:
    """Learn travel times from the timed training trips; score the timed test trips' total time from each of
    ``config.duration_fractions`` of it (``models.timing.scoring``), destinations from the population model."""
    network = graph.network
    train = [trips[i] for i in train_index if trips[i].traversals is not None]
    traversals = Traversals.concatenate([t.traversals for t in train if t.traversals is not None])
    if traversals.n == 0:
        return {}, {}
    bands = TimeBands(config.timezone)
    model = fit_travel_times(network, traversals, bands, rng=np.random.default_rng(config.seed))
    totals = np.array([t.times[-1] - t.times[0] for t in train if t.times is not None and t.times[-1] > t.times[0]])
    destinations = MaxEntDestinations(population)
    posted = travel_time_s(network)

    def predictions(index: Iterable[int], fraction: float) -> list[tuple[DurationCase, CasePrediction]]:
        out = []
        for i in index:
            trip = trips[i]
            if trip.times is None or trip.positions is None:
                continue
            case = cut_trip(trip.path, network.length_m, trip.times, trip.positions, fraction)
            if case is None:
                continue
            posterior = destinations.for_trip(int(case.prefix[0]), trip.user, trip.group).posterior(case.prefix)
            planner = population.planner_for(trip.user, trip.group)
            out.append((case, predict_case(case, posterior, planner, model, posted, network.length_m, totals)))
        return out

    # Calibration cases: the newest timed training trips (up to CALIBRATION_TRIPS), cut the same way.
    timed_train = [i for i in train_index if trips[i].times is not None]
    calibration_index = sorted(timed_train, key=lambda i: trips[i].start)[-CALIBRATION_TRIPS:]
    out: dict[float, DurationScores] = {}
    calibrations = {}
    for fraction in config.duration_fractions:
        seen = predictions(calibration_index, fraction)
        calibration = Calibration.fit([p for _, p in seen], np.array([c.total_s - c.elapsed_s for c, _ in seen]))
        calibrations[f"{fraction:g}"] = {
            "shift": round(calibration.shift, 3),
            "widen": round(calibration.widen, 3),
            "point_shift": round(calibration.point_shift, 3),
        }
        scores = DurationScores()
        for case, prediction in predictions(test_index, fraction):
            record(scores, case, prediction, calibration)
        out[fraction] = scores
    fitted = {
        "training_traversals": traversals.n,
        "segments_seen": int((model.profile.traversals > 0).sum()),
        "trip_pace_tau2": round(model.moments.tau2, 4),
        "timezone": config.timezone,
        "calibration": calibrations,
    }
    return out, fitted


def _periods(
    trips: Sequence[EvaluationTrip], train_index: NDArray[np.int64], test_index: NDArray[np.int64]
) -> dict[str, float | None]:
    """First and last start time (epoch s) of the training and the test trips, and the gap between the last
    training trip and the first test trip (None where trips have no times)."""

    def span(index: NDArray[np.int64]) -> tuple[float | None, float | None]:
        starts = np.array([trips[i].start for i in index], dtype=np.float64)
        starts = starts[np.isfinite(starts)]
        return (float(starts.min()), float(starts.max())) if starts.size else (None, None)

    train_first, train_last = span(train_index)
    test_first, test_last = span(test_index)
    gap = None if train_last is None or test_first is None else test_first - train_last
    return {
        "train_first": train_first,
        "train_last": train_last,
        "test_first": test_first,
        "test_last": test_last,
        "gap_s": gap,
    }


# ---- the report ------------------------------------------------------------------------------------------
