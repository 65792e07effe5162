"""The training job: stored trips → population, group and user weights with held-out metrics → new active
weights rows, all activated in one transaction at the end.

A job runs on the worker that claimed it. While it runs, a heartbeat thread stores its progress every few
seconds; if the job stops being this worker's (a reaper decided the worker was dead), the job gives up.
A failing job is marked failed with the reason and leaves the previously active weights active; a killed
one is noticed by its stale heartbeat (``queries.reap_stale_jobs``). Rerunning is safe: every run inserts
new rows.
"""

from __future__ import annotations

import math
import threading
import traceback
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from app.db import queries
from app.db.base import utc_now
from app.db.engine import transaction
from app.db.tables import Network, TrainingJob
from app.io.artifacts import load_network
from app.jobs.executors import Executor, LocalExecutor
from models.errors import ProcabError
from models.evaluation.scores import planned_route_matches
from models.matching.cleaning import clean_path
from models.maxent.attributes import STRENGTHS as ATTRIBUTE_STRENGTHS
from models.maxent.attributes import AttributeEncoding, fit_attributes, missing_columns
from models.maxent.destinations import PriorChoice, SegmentIndex, choose_prior
from models.maxent.driver_types import driver_log_likelihoods, fit_driver_types, type_posterior
from models.maxent.graph import TurnGraph
from models.maxent.learning import (
    MEMBER_STRENGTHS,
    STRENGTH_SAMPLE,
    FitTask,
    MaxEntIRL,
    Parents,
    TripData,
    fit_hierarchical,
    trip_data,
    trip_log_likelihoods,
)
from models.maxent.margin import PerronStarts, inverse_perron, spectral_radius_bound
from models.maxent.residuals import RESIDUAL_STRENGTH, fit_with_residuals
from models.network.features import FEATURE_SET_VERSION, travel_time_s
from models.network.planning import RoutePlanner, profile_turn_costs

SCOPES = ("all", "users")
#: the most latent driver types a training may be asked for ("auto" tries 1 … AUTO_TYPES)
MAX_TYPES = 20
AUTO_TYPES = 5
#: where fit_hierarchical's levels start, as fractions of the fitting
LEVEL_STARTS = (0.2, 0.3, 0.4, 0.6, 1.0)


class JobLostError(ProcabError):
    """The job is no longer this worker's to run (it was reaped or cancelled)."""


class TrainingError(ProcabError):
    """The job cannot train: no trips, a missing network artifact, bad parameters."""


@dataclass(frozen=True)
class TrainingParameters:
    """What a training job may be told (stored with the job)."""

    #: users whose latest share of trips is held out for the metrics need at least this many trips
    min_trips_for_holdout: int = 5
    holdout_share: float = 0.2
    strengths: tuple[float, ...] = MEMBER_STRENGTHS
    #: at most this many members choose each level's shrinkage strength
    strength_sample: int = STRENGTH_SAMPLE
    population_l2: float = 1.0
    #: learn one reward per segment with the population's θ (``models.maxent.residuals``), of this prior strength
    residuals: bool = True
    residual_strength: float = RESIDUAL_STRENGTH
    max_iter: int = 100
    #: a driver's weights are this many Newton steps from their group's, a group's from the population's
    #: (``newton_from_prior``); 0: fitted to convergence
    user_steps: int = 1
    group_steps: int = 2
    seed: int = 0
    #: for scope "users": whom to refit (toward their group's active weights)
    users: list[str] = field(default_factory=list)
    #: latent driver types (``models.maxent.driver_types``): 0 none, K types, or "auto" (K from 1 to 5 by BIC);
    #: stored as weights rows of scope "type", keys t0 … t(K−1); every driver's own weights are then shrunk toward
    #: their most probable type instead of their group
    types: int | str = 0
    #: attribute columns of ``users import`` to learn preferences from (``models.maxent.attributes``); empty: none.
    #: Stored as weights rows of scope "attribute", one per combination of levels the known users have
    attributes: list[str] = field(default_factory=list)
    #: the road features the attributes act on (empty: ``models.maxent.attributes.ATTRIBUTE_FEATURES``)
    attribute_features: list[str] = field(default_factory=list)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> TrainingParameters:
        known = {name for name in cls.__dataclass_fields__}
        unknown = sorted(set(data) - known)
        if unknown:
            raise TrainingError(f"unknown training parameters: {', '.join(unknown)}")
        values = dict(data)
        if "strengths" in values:
            values["strengths"] = tuple(float(s) for s in values["strengths"])
        parameters = cls(**values)
        if not 0.0 < parameters.holdout_share < 1.0:
            raise TrainingError("holdout_share must lie strictly between 0 and 1")
        if not parameters.strengths or min(parameters.strengths) <= 0:
            raise TrainingError("strengths must be positive numbers")
        for name in ("user_steps", "group_steps"):
            steps = getattr(parameters, name)
            if isinstance(steps, bool) or not isinstance(steps, int) or not 0 <= steps <= 100:
                raise TrainingError(f"{name} must be a whole number from 0 (fit to convergence) to 100")
        types = parameters.types
        if not (
            types == "auto" or (isinstance(types, int) and not isinstance(types, bool) and 0 <= types <= MAX_TYPES)
        ):
            raise TrainingError(f"types must be a whole number from 0 (none) to {MAX_TYPES}, or 'auto'")
        for name in ("attributes", "attribute_features"):
            names = getattr(parameters, name)
            if not isinstance(names, list) or not all(isinstance(n, str) and n for n in names):
                raise TrainingError(f"{name} must be a list of names")
            if len(set(names)) != len(names):
                raise TrainingError(f"{name} names a column twice")
        if parameters.residual_strength <= 0:
            raise TrainingError("residual_strength must be a positive number")
        return parameters

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        data["strengths"] = list(self.strengths)
        return data


class _Heartbeat:
    """Stores the job's progress every ``interval_s`` from a background thread (and on demand)."""

    def __init__(self, factory: sessionmaker[Session], job_id: int, worker: str, interval_s: float) -> None:
        self.factory, self.job_id, self.worker, self.interval_s = factory, job_id, worker, interval_s
        self.progress, self.stage = 0.0, "starting"
        self.lost = False
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name=f"procab-heartbeat-{job_id}", daemon=True)

    def __enter__(self) -> _Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def set(self, progress: float, stage: str | None = None) -> None:
        with self._lock:
            self.progress = progress
            if stage is not None:
                self.stage = stage

    def beat(self) -> None:
        with self._lock:
            progress, stage = self.progress, self.stage
        with transaction(self.factory) as session:
            if not queries.report_progress(
                session, job_id=self.job_id, worker=self.worker, progress=progress, stage=stage
            ):
                self.lost = True

    def check(self) -> None:
        if self.lost:
            raise JobLostError(f"job {self.job_id} is no longer run by {self.worker}")

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.beat()
            except Exception:  # a busy database must not kill the job; the next beat retries
                continue


@dataclass
class _Split:
    train: list[queries.TrainingTrip]
    held_out: list[queries.TrainingTrip]


def split_by_time(trips: list[queries.TrainingTrip], parameters: TrainingParameters) -> _Split:
    """Per user, the latest ``holdout_share`` of trips (at least one) is held out when the user has
    ``min_trips_for_holdout`` trips or more; everything else trains."""
    by_user: dict[str, list[queries.TrainingTrip]] = defaultdict(list)
    for trip in trips:
        by_user[trip.user].append(trip)
    train, held_out = [], []
    for user_trips in by_user.values():
        user_trips.sort(key=lambda t: (t.started_at is None, t.started_at or 0, t.trip_id))
        n_out = 0
        if len(user_trips) >= parameters.min_trips_for_holdout:
            n_out = max(1, math.floor(parameters.holdout_share * len(user_trips)))
        train.extend(user_trips[: len(user_trips) - n_out])
        held_out.extend(user_trips[len(user_trips) - n_out :])
    return _Split(train, held_out)


#: Perron vectors of the rows whose vectors start each held-out bound's iterations, per process
_STARTS: dict[bytes, PerronStarts] = {}
_STARTS_LOCK = threading.Lock()


def _perron_starts(graph: TurnGraph, theta: np.ndarray | None) -> PerronStarts | None:
    """Both Perron vectors at θ (the population's: every row of a run is near it), computed once per process."""
    if theta is None:
        return None
    key = np.asarray(theta, dtype=np.float64).tobytes()
    with _STARTS_LOCK:
        if key in _STARTS:
            return _STARTS[key]
    found = inverse_perron(graph.ordering, graph.network, graph.rewards(theta), 1.0)
    starts: PerronStarts | None = None if found is None else {"right": found.right, "left": found.left}
    if starts is not None:
        with _STARTS_LOCK:
            _STARTS.clear()  # one run's population at a time
            _STARTS[key] = starts
    return starts


@dataclass(frozen=True, eq=False)
class ScoreTask:
    """Held-out metrics of one fitted weights row, run wherever the fits ran (``GraphTask``)."""

    theta: np.ndarray
    paths: tuple[np.ndarray, ...]  # the row's held-out trips' matched segment paths
    fastest_match: tuple[float, ...]  # the fastest route's match on each, computed once for the run
    starts_from: np.ndarray | None = None  # θ whose Perron vectors start the bound's iterations

    def run(self, graph: TurnGraph) -> dict[str, Any]:
        """The certified bound on ρ(exp(θ·f)) (≤ ``models.maxent.margin.MARGIN`` for every row a fit writes), the
        mean held-out log-likelihood, and the MAP route's match against the fastest route's (seed Table 2)."""
        theta = self.theta
        starts = _perron_starts(graph, self.starts_from)
        starts = None if starts is None else dict(starts)  # the bound's iterations update their copy
        rewards = graph.rewards(theta)
        bound = spectral_radius_bound(graph.network, rewards, ordering=graph.ordering, starts=starts)
        if not self.paths:
            return {"spectral_radius_bound": bound, "held_out_trips": 0}
        data = trip_data(graph, list(self.paths))
        log_likelihood = trip_log_likelihoods(graph, theta, data)
        ours = planned_route_matches(RoutePlanner(graph.network, -rewards, landmarks=0), self.paths)
        return {
            "spectral_radius_bound": bound,
            "held_out_trips": len(self.paths),
            "held_out_log_likelihood": float(np.mean(log_likelihood)),
            "route_match": float(np.mean(ours)),
            "fastest_route_match": float(np.mean(self.fastest_match)),
            "share_route_match_90": float(np.mean(np.asarray(ours) >= 0.9)),
        }


def _fastest_matches(graph: TurnGraph, trips: list[queries.TrainingTrip]) -> dict[int, float]:
    """Each held-out trip's fastest route's match (seed Table 2's baseline), by trip id."""
    planner = RoutePlanner(graph.network, profile_turn_costs(graph.network, "fastest", travel_time_s(graph.network)))
    matches = planned_route_matches(planner, [np.asarray(t.segment_path, dtype=np.int64) for t in trips])
    return {trip.trip_id: float(match) for trip, match in zip(trips, matches, strict=True)}


def _load_graph(data_dir: Path, network: Network) -> TurnGraph:
    try:
        artifact = load_network(data_dir, network.name, network.version)
    except ProcabError as exc:
        raise TrainingError(f"network {network.name} version {network.version}: {exc}") from None
    return TurnGraph(artifact.network, artifact.features)


def run_job(
    factory: sessionmaker[Session],
    *,
    data_dir: Path,
    job_id: int,
    worker: str,
    executor: Executor | None = None,
    heartbeat_s: float = 5.0,
    on_progress: Callable[[float, str], None] | None = None,
) -> dict[str, Any]:
    """Run a claimed job to the end: succeeded with its result, or failed with the reason (then raised)."""
    executor = executor or LocalExecutor()
    with transaction(factory) as session:
        job = queries.get_job(session, job_id=job_id)
        if job.status != "running" or job.worker != worker:
            raise JobLostError(f"job {job_id} is {job.status}, not running on {worker}")
        network = session.get(Network, job.network_id)
        assert network is not None
        scope, raw_parameters = job.scope, dict(job.parameters)
    heartbeat = _Heartbeat(factory, job_id, worker, heartbeat_s)

    def progress(fraction: float, stage: str | None = None) -> None:
        heartbeat.set(fraction, stage)
        if on_progress is not None:
            on_progress(fraction, stage or heartbeat.stage)

    try:
        with heartbeat:
            parameters = TrainingParameters.from_json(raw_parameters)
            result = _train(factory, data_dir, network, job_id, scope, parameters, executor, progress, heartbeat)
    except Exception as exc:
        reason = f"{type(exc).__name__}: {exc}"
        detail = "".join(traceback.format_exception(exc)[-6:])
        with transaction(factory) as session:
            queries.fail_job(session, job_id=job_id, error=f"{reason}\n\n{detail}")
        raise
    return result


def _train(
    factory: sessionmaker[Session],
    data_dir: Path,
    network: Network,
    job_id: int,
    scope: str,
    parameters: TrainingParameters,
    executor: Executor,
    progress: Callable[[float, str | None], None],
    heartbeat: _Heartbeat,
) -> dict[str, Any]:
    if scope not in SCOPES:
        raise TrainingError(f"unknown scope {scope!r}: use one of {', '.join(SCOPES)}")
    progress(0.01, f"loading network {network.name}")
    graph = _load_graph(data_dir, network)
    if list(graph.feature_names) != list(network.feature_names):
        raise TrainingError("the network artifact's features differ from the registered ones")
    with factory() as session:
        trips = queries.training_trips(
            session, network_id=network.id, users=parameters.users if scope == "users" else None
        )
        active = queries.active_weights(session, network_id=network.id)
        user_groups = dict(queries.user_groups(session, users=sorted({t.user for t in trips})))
        known_attributes = queries.user_attributes(session) if scope != "all" else {}
    if not trips:
        raise TrainingError(f"no matched trips with two or more segments on network {network.name}")
    split = split_by_time(trips, parameters)
    if not split.train:
        raise TrainingError("every trip was held out; nothing left to train on")
    # Learn from the paths without matching spurs (a step into a side street and straight back).
    data = trip_data(
        graph, [clean_path(graph.network, np.asarray(t.segment_path, dtype=np.int64)) for t in split.train]
    )
    rng = np.random.default_rng(parameters.seed)

    # fit_hierarchical announces each level with the fraction it starts at; fits finishing in between
    # move the bar through that level's window.
    announced: dict[str, Any] = {"stage": "fitting", "start": 0.0}

    def fitting_progress(stage: str, fraction: float) -> None:
        heartbeat.check()
        announced["stage"], announced["start"] = stage, fraction
        progress(0.05 + 0.8 * fraction, stage)

    def fits_done(finished: int, total: int) -> None:
        start = float(announced["start"])
        end = min((b for b in LEVEL_STARTS if b > start), default=1.0)
        progress(
            0.05 + 0.8 * (start + (end - start) * finished / total), f"{announced['stage']} ({finished}/{total} fits)"
        )

    def scores_done(finished: int, total: int) -> None:
        progress(
            0.86 + 0.12 * finished / total, f"scoring held-out trips of {total} weights rows ({finished}/{total} rows)"
        )

    new: list[queries.NewWeights] = []
    thetas: dict[tuple[str, str], np.ndarray] = {}
    types_found: _Types | None = None
    attributes_found: _Attributes | None = None
    prior_of: dict[str, str] = {}  # each fitted user's prior: "type t1" or "group g"
    strengths: dict[str, float] = {}
    # Per-segment residuals: a full run learns them with the population's θ, and every level is fitted on
    # top of them; a users run fits on top of the active population's.
    population: np.ndarray | None = None
    residuals: np.ndarray | None = None
    residuals_from: int | str | None = None
    if scope == "all" and parameters.residuals:
        fitting_progress("population: θ and per-segment residuals", 0.0)
        population, residuals = fit_with_residuals(
            graph,
            data,
            l2=parameters.population_l2,
            strength=parameters.residual_strength,
            max_iter=parameters.max_iter,
            progress=lambda stage: fitting_progress(f"population: {stage}", 0.0),
        )
        residuals_from = "run"
    elif scope != "all":
        with factory() as session:
            active_population = queries.active_weights(session, network_id=network.id).get(("population", ""))
            if active_population is not None:
                residuals = queries.segment_rewards_of(session, active_population)
                residuals_from = active_population.id if residuals is not None else None
    graph = graph.with_segment_rewards(residuals)
    with executor.bind(graph, on_done=fits_done) as fit_many:
        if scope == "all":
            user_parents: Parents | None = None
            if (parameters.types or parameters.attributes) and population is None:
                fitting_progress("population: θ", 0.0)
                population = (
                    MaxEntIRL(l2=parameters.population_l2, max_iter=parameters.max_iter).fit(graph, data).theta_
                )
            if parameters.attributes:
                assert population is not None
                fitting_progress(f"attributes: effects of {', '.join(parameters.attributes)}", 0.0)
                with factory() as session:
                    known = queries.user_attributes(session)
                attributes_found = _fit_attributes(graph, data, split.train, known, population, parameters)
                thetas.update({("attribute", key): theta for key, theta in attributes_found.theta.items()})
                cells = {u: k for u, k in attributes_found.user_keys.items() if k in attributes_found.theta}
                user_parents = Parents(cells, attributes_found.theta)
            if parameters.types:
                # Types first: every driver's own weights are then shrunk toward their most probable type instead
                # of their group (held-out better for few trips and many: ``python -m benchmarks.types
                # --new-drivers``); groups are still fitted, for drivers without trips.
                assert population is not None
                fitting_progress("types: latent driver types by EM", 0.0)
                types_found = _fit_types(
                    graph, data, [t.user for t in split.train], population, parameters, rng,
                    lambda stage: fitting_progress(f"types: {stage}", 0.0),
                )  # fmt: skip
                thetas.update({("type", f"t{k}"): theta for k, theta in enumerate(types_found.theta)})
                user_parents = Parents(
                    types_found.user_types,
                    {f"t{k}": theta for k, theta in enumerate(types_found.theta)},
                )
            fitted = fit_hierarchical(
                graph,
                data,
                [t.user for t in split.train],
                [t.group for t in split.train],
                strengths=parameters.strengths,
                population_l2=parameters.population_l2,
                max_iter=parameters.max_iter,
                strength_sample=parameters.strength_sample,
                rng=rng,
                fit_many=fit_many,
                progress=fitting_progress,
                population=population,
                user_steps=parameters.user_steps or None,
                group_steps=parameters.group_steps or None,
                user_parents=user_parents,
            )
            thetas[("population", "")] = fitted.population
            thetas.update({("group", str(k)): v for k, v in fitted.groups.items()})
            thetas.update({("user", str(k)): v for k, v in fitted.users.items()})
            strengths = {"group": fitted.group_strength, "user": fitted.user_strength}
            for trip in split.train:
                if types_found is not None:
                    prior_of[trip.user] = f"type {types_found.user_types[trip.user]}"
                elif user_parents is not None and trip.user in user_parents.of:
                    prior_of[trip.user] = f"attribute {user_parents.of[trip.user]}"
                else:
                    prior_of[trip.user] = f"group {trip.group}"
        else:
            refitted, prior_of = _refit_users(
                graph,
                data,
                split.train,
                user_groups,
                active,
                fit_many,
                parameters.user_steps or None,
                fitting_progress,
                known_attributes,
            )
            thetas.update(refitted)
            strengths = {"user": _active_user_strength(active)}
    heartbeat.check()

    heldout_by_user: dict[str, list[queries.TrainingTrip]] = defaultdict(list)
    for trip in split.held_out:
        heldout_by_user[trip.user].append(trip)
    train_counts: dict[tuple[str, str], int] = defaultdict(int)
    type_of: dict[str, str] = {} if types_found is None else types_found.user_types
    attribute_of: dict[str, str] = {} if attributes_found is None else attributes_found.user_keys
    for trip in split.train:
        train_counts[("population", "")] += 1
        train_counts[("group", trip.group)] += 1
        train_counts[("user", trip.user)] += 1
        if trip.user in type_of:
            train_counts[("type", type_of[trip.user])] += 1
        if trip.user in attribute_of:
            train_counts[("attribute", attribute_of[trip.user])] += 1
    fastest = _fastest_matches(graph, split.held_out)
    levels = list(thetas)
    tasks = []
    for level, key in levels:
        if level == "population":
            held = split.held_out
        elif level == "group":
            held = [t for t in split.held_out if t.group == key]
        elif level == "type":  # the held-out trips of the drivers whose most probable type it is
            held = [t for t in split.held_out if type_of.get(t.user) == key]
        elif level == "attribute":  # the held-out trips of the drivers with this combination of levels
            held = [t for t in split.held_out if attribute_of.get(t.user) == key]
        else:
            held = heldout_by_user.get(key, [])
        tasks.append(
            ScoreTask(
                thetas[(level, key)],
                tuple(np.asarray(t.segment_path, dtype=np.int64) for t in held),
                tuple(fastest[t.trip_id] for t in held),
                thetas.get(("population", "")),
            )
        )
    progress(0.86, f"scoring held-out trips of {len(tasks)} weights rows")
    with executor.bind(graph, on_done=scores_done) as run_many:
        scores = run_many(tasks)
    for (level, key), metrics in zip(levels, scores, strict=True):
        metrics["train_trips"] = train_counts[(level, key)]
        if level in strengths:
            metrics["shrinkage_strength"] = strengths[level]
        if level == "user" and key in prior_of:
            metrics["prior"] = prior_of[key]
        if level == "attribute" and attributes_found is not None:
            metrics.update(attributes_found.row_metrics(key))
        if level == "type" and types_found is not None:
            metrics["mixing_weight"] = types_found.mixing[key]
            metrics["drivers"] = sum(1 for t in type_of.values() if t == key)
        carries = level == "population" and residuals_from == "run"
        new.append(
            queries.NewWeights(
                level,
                key,
                [float(x) for x in thetas[(level, key)]],
                metrics,
                segment_rewards=residuals if carries else None,
                residuals_from=None if carries else residuals_from,
            )
        )
    heartbeat.check()

    if scope == "all":  # the destination prior's bandwidth and weight of a driver's own ends, on held-out ends
        choice = destination_prior_choice(graph, split.train + split.held_out)
        for row in new:
            if row.scope == "population":
                row.metrics.update(queries.prior_choice_metrics(choice))
    progress(0.98, "storing and activating weights")
    population_metrics = next((w.metrics for w in new if w.scope == "population"), None)
    summary = {
        "weights": len(new),
        "users": sum(w.scope == "user" for w in new),
        "groups": sum(w.scope == "group" for w in new),
        "train_trips": len(split.train),
        "held_out_trips": len(split.held_out),
        "executor": executor.name,
        "population": population_metrics,
    }
    if types_found is not None:
        summary["types"] = types_found.summary()
    if attributes_found is not None:
        summary["attributes"] = attributes_found.summary()
    with transaction(factory) as session:
        job = session.get(TrainingJob, job_id, with_for_update=True)
        if job is None or job.status != "running" or job.worker != heartbeat.worker:
            raise JobLostError(f"job {job_id} was taken from {heartbeat.worker} before it finished")
        rows = queries.store_and_activate(
            session,
            network=session.merge(network),
            job_id=job_id,
            feature_names=graph.feature_names,
            feature_set_version=FEATURE_SET_VERSION,
            weights=new,
        )
        summary["weights_ids"] = [rows[0].id, rows[-1].id]
        job.status, job.progress, job.stage = "succeeded", 1.0, "done"
        job.result, job.finished_at = summary, utc_now()
    progress(1.0, "done")
    return summary


def destination_prior_choice(graph: TurnGraph, trips: Sequence[queries.TrainingTrip]) -> PriorChoice:
    """The destination prior's ``PriorChoice`` (``choose_prior``) over the whole trips among ``trips``, in the
    order they started, as serving builds the prior from the stored whole trips and ``procab evaluate`` from
    its training trips."""
    whole = sorted(
        (t for t in trips if t.kind == "trip"), key=lambda t: (t.started_at is None, t.started_at or 0, t.trip_id)
    )
    return choose_prior(
        graph.network, SegmentIndex(graph.network),
        np.array([t.segment_path[0] for t in whole], dtype=np.int64),
        np.array([t.segment_path[-1] for t in whole], dtype=np.int64), [t.user for t in whole],
    )  # fmt: skip


@dataclass(frozen=True)
class _Types:
    """A training's latent driver types: θ per type (K, d), mixing weight per type key, each user's posterior
    over types and most probable type, and the BIC of every K tried."""

    theta: np.ndarray
    mixing: dict[str, float]
    posterior: dict[str, list[float]]
    user_types: dict[str, str]
    bic: dict[int, float]

    def summary(self) -> dict[str, Any]:
        return {
            "k": int(self.theta.shape[0]),
            "mixing": self.mixing,
            "bic": {str(k): round(v, 1) for k, v in self.bic.items()},
            "posterior": self.posterior,
        }


def _fit_types(
    graph: TurnGraph,
    data: TripData,
    users: list[str],
    population: np.ndarray,
    parameters: TrainingParameters,
    rng: np.random.Generator,
    progress: Callable[[str], None] | None = None,
) -> _Types:
    """EM over the training trips' drivers (``models.maxent.driver_types``), K given or chosen by BIC."""
    mixture, bic, names = fit_driver_types(
        graph, data, users, parameters.types, rng, population=population, max_types=AUTO_TYPES, progress=progress
    )
    keys = [f"t{k}" for k in range(mixture.n_types)]
    return _Types(
        theta=mixture.theta,
        mixing={key: round(float(np.exp(w)), 6) for key, w in zip(keys, mixture.log_weights, strict=True)},
        posterior={
            str(user): [round(float(p), 6) for p in mixture.responsibilities[u]] for u, user in enumerate(names)
        },
        user_types={str(user): keys[int(mixture.labels[u])] for u, user in enumerate(names)},
        bic={int(k): float(v) for k, v in bic.items()},
    )


@dataclass(frozen=True)
class _Attributes:
    """A training's attribute model: the encoding, θ per combination of levels the known users have (keyed by
    ``AttributeEncoding.key``), every known user's combination, the effect strength chosen and its scores."""

    encoding: AttributeEncoding
    theta: dict[str, np.ndarray]
    user_keys: dict[str, str]
    strength: float
    scores: dict[float, float]
    effects: dict[str, Any]

    def row_metrics(self, key: str) -> dict[str, Any]:
        return {
            "encoding": self.encoding.to_json(),
            "effect_strength": self.strength,
            "users": sum(1 for k in self.user_keys.values() if k == key),
        }

    def summary(self) -> dict[str, Any]:
        return {
            "columns": [c.name for c in self.encoding.columns],
            "levels": self.encoding.level_names,
            "combinations": len(self.theta),
            "effect_strength": self.strength,
            "held_out_drivers_log_likelihood": {f"{k:g}": round(v, 4) for k, v in self.scores.items()},
            "switched_off": self.strength >= max(ATTRIBUTE_STRENGTHS),
            **self.effects,
        }


def _fit_attributes(
    graph: TurnGraph,
    data: TripData,
    train: list[queries.TrainingTrip],
    known: dict[str, dict[str, Any]],
    population: np.ndarray,
    parameters: TrainingParameters,
) -> _Attributes:
    """θ_0 and the attributes' effects from the training trips (``models.maxent.attributes.fit_attributes``), the
    effects' strength chosen by held-out drivers; then θ of every combination of levels any known user has
    (trips or not)."""
    missing = missing_columns(list(known.values()), parameters.attributes)
    if missing:
        raise TrainingError(f"no user has the attribute {', '.join(missing)} (see `procab users import`)")
    try:
        fitted = fit_attributes(
            graph, data, [t.user for t in train], known, parameters.attributes, start=population,
            features=parameters.attribute_features or None, l2=parameters.population_l2,
            rng=np.random.default_rng(parameters.seed), max_iter=parameters.max_iter,
        )  # fmt: skip
    except ValueError as exc:
        raise TrainingError(str(exc)) from None
    names = fitted.encoding.level_names
    effects = {
        "features": [graph.feature_names[i] for i in fitted.weights.crossed],
        "effects": {names[k]: [round(float(x), 6) for x in fitted.weights.effects[k]] for k in range(len(names))},
    }
    return _Attributes(fitted.encoding, fitted.theta, fitted.key_of, fitted.strength, fitted.scores, effects)


def _active_user_strength(active: dict[tuple[str, str], Any]) -> float:
    """The user shrinkage strength the last full training chose (16 trips if there was none)."""
    for (level, _), row in active.items():
        if level == "user" and "shrinkage_strength" in row.metrics:
            return float(row.metrics["shrinkage_strength"])
    return 16.0


def _refit_users(
    graph: TurnGraph,
    data: TripData,
    train: list[queries.TrainingTrip],
    user_groups: dict[str, str],
    active: dict[tuple[str, str], Any],
    fit_many: Any,
    steps: int | None,
    progress: Callable[[str, float], None],
    attributes: dict[str, dict[str, Any]],
) -> tuple[dict[tuple[str, str], np.ndarray], dict[str, str]]:
    """Scope "users": each listed user refitted toward their most probable active type (from their trips: the
    posterior ``models.maxent.driver_types.type_posterior``) when types are active, else toward the active row of
    their combination of attributes, else toward their group's active weights (else the population's).
    Returns the θs and each user's prior ("type t1", "attribute age=30–45", "group g")."""
    members: dict[str, list[int]] = defaultdict(list)
    for i, trip in enumerate(train):
        members[trip.user].append(i)
    strength = _active_user_strength(active)
    types = sorted((key, row) for (level, key), row in active.items() if level == "type")
    combinations = {key: row for (level, key), row in active.items() if level == "attribute"}
    cells: dict[str, str] = {}  # user → their combination's key, where it has an active row
    if combinations:
        encoding = AttributeEncoding.from_json(next(iter(combinations.values())).metrics["encoding"])
        for user in members:
            key = encoding.key(attributes.get(user, {}))
            if key in combinations:
                cells[user] = key
    most_probable: dict[str, int] = {}
    if types:  # every listed user's posterior at once: one factorisation per type
        names = list(members)
        owner = np.empty(data.n_trips, dtype=np.int64)
        for u, user in enumerate(names):
            owner[members[user]] = u
        theta = np.array([row.theta for _, row in types], dtype=np.float64)
        mixing = np.array([float(row.metrics.get("mixing_weight", 1.0 / len(types))) for _, row in types])
        posterior, _ = type_posterior(
            driver_log_likelihoods(graph, theta, data, owner, len(names)), np.log(np.maximum(mixing, 1e-300))
        )
        most_probable = {user: int(posterior[u].argmax()) for u, user in enumerate(names)}
    tasks, keys, priors = [], [], {}
    for user, index in members.items():
        own = data.subset(np.asarray(index))
        if types:
            key, prior_row = types[most_probable[user]]
            priors[user] = f"type {key}"
        elif user in cells:
            prior_row = active[("attribute", cells[user])]
            priors[user] = f"attribute {cells[user]}"
        else:
            group = user_groups.get(user, "default")
            prior_row = active.get(("group", group))
            priors[user] = f"group {group}"
            if prior_row is None:
                prior_row = active.get(("population", ""))
                priors[user] = "population"
        if prior_row is None:
            raise TrainingError("scope 'users' needs trained group or population weights: train scope 'all' first")
        tasks.append(FitTask(own, np.asarray(prior_row.theta), strength, newton_steps=steps))
        keys.append(("user", user))
    toward = "their types" if types else "their attributes' or groups' weights" if cells else "their groups"
    progress(f"users: fitting {len(tasks)} users toward {toward}", 0.1)
    return dict(zip(keys, fit_many(tasks), strict=True)), priors
