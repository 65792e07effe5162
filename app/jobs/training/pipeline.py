"""The training job: stored trips → population, group and user weights with held-out metrics → new active
weights rows, all activated in one transaction at the end.

A run is a pipeline of typed stages: ``load`` (one read of the trips, the active rows and the users' groups
and attributes) → ``split_by_time`` → ``fit_residuals`` → ``fit_levels`` (attributes, types, the hierarchy; or
a users-only refit) → ``score`` (held-out metrics of every row) → ``weights_rows`` → ``store``.

A job runs on the worker that claimed it. While it runs, a heartbeat thread stores its progress every few
seconds; if the job stops being this worker's (a reaper decided the worker was dead), the job gives up.
A failing job is marked failed with the reason and leaves the previously active weights active; a killed
one is noticed by its stale heartbeat (``queries.reap_stale_jobs``). Rerunning is safe: every run inserts
new rows.
"""

from __future__ import annotations

import threading
import traceback
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy.orm import Session, sessionmaker

from app.db import queries
from app.db.base import utc_now
from app.db.engine import transaction
from app.db.tables import Network, TrainingJob, Weights
from app.io.artifacts import load_network
from app.jobs.executors import Executor, LocalExecutor, RunMany
from app.jobs.training.levels import (
    AttributeModel,
    DriverTypes,
    active_user_strength,
    fit_attribute_model,
    fit_types,
    refit_users,
)
from app.jobs.training.parameters import (
    SCOPES,
    JobLostError,
    Split,
    TrainingError,
    TrainingParameters,
    split_by_time,
)
from app.jobs.training.scoring import ScoreTask, fastest_matches
from models.errors import ProcabError
from models.matching.cleaning import clean_path
from models.maxent.destinations import PriorChoice, SegmentIndex, choose_prior
from models.maxent.graph import TurnGraph
from models.maxent.hierarchy import Parents, fit_hierarchical
from models.maxent.learning import MaxEntIRL, TripData, trip_data
from models.maxent.progress import EndingSoon, held_out_ending
from models.maxent.residuals import fit_with_residuals
from models.network.features import FEATURE_SET_VERSION

#: where fit_hierarchical's levels start, as fractions of the fitting
LEVEL_STARTS = (0.2, 0.3, 0.4, 0.6, 1.0)
#: a weights row's level and key: ("population", ""), ("group", g), ("user", u), ("type", "t0"), ("attribute", k)
RowKey = tuple[str, str]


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


def destination_ending(
    graph: TurnGraph,
    theta: NDArray[np.float64],
    trips: Sequence[queries.TrainingTrip],
    choice: PriorChoice,
    parameters: TrainingParameters,
) -> EndingSoon:
    """How much the served best guess is pulled toward the car (``held_out_ending``): chosen on the whole trips
    among ``trips`` in the order they started, on ``graph`` (no residuals) from the population's ``theta``,
    under the destination prior's ``choice``, as ``procab evaluate``'s trip-progress row does."""
    whole = sorted(
        (t for t in trips if t.kind == "trip"), key=lambda t: (t.started_at is None, t.started_at or 0, t.trip_id)
    )
    # Without matching spurs, as θ is learned (``_train``).
    paths = [clean_path(graph.network, np.asarray(t.segment_path, dtype=np.int64)) for t in whole]
    users = [t.user for t in whole]
    return held_out_ending(graph, paths, users, choice, theta_start=theta, l2=parameters.population_l2)


@dataclass(frozen=True)
class TrainingInput:
    """What a run reads, once: the network's graph, its matched trips, the active weights rows, and the users'
    groups and attributes."""

    graph: TurnGraph
    trips: list[queries.TrainingTrip]
    active: dict[RowKey, Weights]
    user_groups: dict[str, str]
    attributes: dict[str, dict[str, Any]]
    #: the active population row's per-segment residuals (what a users-only run fits on top of)
    active_residuals: np.ndarray | None = None


@dataclass(frozen=True)
class Residuals:
    """The per-segment residuals every row of a run is fitted on top of: learned by this run (its population
    row carries them), taken from an active row (``carrier_id``), or none."""

    values: np.ndarray | None = None
    learned: bool = False
    carrier_id: int | None = None


@dataclass
class FittedLevels:
    """θ of every row a run fits, by level and key, with what the rows' metrics say of them."""

    thetas: dict[RowKey, np.ndarray] = field(default_factory=dict)
    strengths: dict[str, float] = field(default_factory=dict)  # the shrinkage strength chosen per level
    prior_of: dict[str, str] = field(default_factory=dict)  # each fitted user's prior: "type t1", "group g", …
    types: DriverTypes | None = None
    attributes: AttributeModel | None = None


class _Progress:
    """The run's progress bar: ``fit_hierarchical`` announces each level with the fraction it starts at, and fits
    finishing in between move the bar through that level's window; scoring has the window after it."""

    def __init__(self, report: Callable[[float, str | None], None], heartbeat: _Heartbeat) -> None:
        self.report, self.heartbeat = report, heartbeat
        self.stage, self.start = "fitting", 0.0

    def fitting(self, stage: str, fraction: float) -> None:
        self.heartbeat.check()
        self.stage, self.start = stage, fraction
        self.report(0.05 + 0.8 * fraction, stage)

    def fits_done(self, finished: int, total: int) -> None:
        end = min((b for b in LEVEL_STARTS if b > self.start), default=1.0)
        fraction = self.start + (end - self.start) * finished / total
        self.report(0.05 + 0.8 * fraction, f"{self.stage} ({finished}/{total} fits)")

    def scores_done(self, finished: int, total: int) -> None:
        stage = f"scoring held-out trips of {total} weights rows ({finished}/{total} rows)"
        self.report(0.86 + 0.06 * finished / total, stage)


def load(
    factory: sessionmaker[Session], data_dir: Path, network: Network, scope: str, parameters: TrainingParameters
) -> TrainingInput:
    """The run's input, in one read of the database."""
    graph = _load_graph(data_dir, network)
    if list(graph.feature_names) != list(network.feature_names):
        raise TrainingError("the network artifact's features differ from the registered ones")
    with factory() as session:
        trips = queries.training_trips(
            session, network_id=network.id, users=parameters.users if scope == "users" else None
        )
        active = queries.active_weights(session, network_id=network.id)
        user_groups = dict(queries.user_groups(session, users=sorted({t.user for t in trips})))
        attributes = queries.user_attributes(session) if scope != "all" or parameters.attributes else {}
        population = active.get(("population", ""))
        residuals = queries.segment_rewards_of(session, population) if population is not None else None
    if not trips:
        raise TrainingError(f"no matched trips with two or more segments on network {network.name}")
    return TrainingInput(graph, trips, active, user_groups, attributes, residuals)


def fit_residuals(
    inputs: TrainingInput, data: TripData, scope: str, parameters: TrainingParameters, progress: _Progress
) -> tuple[Residuals, np.ndarray | None]:
    """The residuals the run fits on top of, and the population's θ when they were learned with it: a full run
    learns them (``models.maxent.residuals``), a users run takes the active population row's."""
    if scope == "all" and parameters.residuals:
        progress.fitting("population: θ and per-segment residuals", 0.0)
        population, values = fit_with_residuals(
            inputs.graph, data, l2=parameters.population_l2, strength=parameters.residual_strength,
            max_iter=parameters.max_iter, progress=lambda stage: progress.fitting(f"population: {stage}", 0.0),
        )  # fmt: skip
        return Residuals(values, learned=True), population
    carrier = inputs.active.get(("population", ""))
    if scope != "all" and carrier is not None and inputs.active_residuals is not None:
        return Residuals(inputs.active_residuals, carrier_id=carrier.id), None
    return Residuals(), None


def fit_all_levels(
    graph: TurnGraph,
    data: TripData,
    split: Split,
    inputs: TrainingInput,
    parameters: TrainingParameters,
    population: np.ndarray | None,
    fit_many: RunMany,
    progress: _Progress,
) -> FittedLevels:
    """Scope "all": the attributes' and types' rows when asked for, then the population, groups and users
    (``fit_hierarchical``), each user shrunk toward their type, their attributes' row or their group."""
    rng = np.random.default_rng(parameters.seed)
    fitted = FittedLevels()
    users = [t.user for t in split.train]
    user_parents: Parents | None = None
    if (parameters.types or parameters.attributes) and population is None:
        progress.fitting("population: θ", 0.0)
        population = MaxEntIRL(l2=parameters.population_l2, max_iter=parameters.max_iter).fit(graph, data).theta_
    if parameters.attributes:
        assert population is not None
        progress.fitting(f"attributes: effects of {', '.join(parameters.attributes)}", 0.0)
        attributes = fit_attribute_model(graph, data, split.train, inputs.attributes, population, parameters)
        fitted.attributes = attributes
        fitted.thetas.update({("attribute", key): theta for key, theta in attributes.theta.items()})
        cells = {u: k for u, k in attributes.user_keys.items() if k in attributes.theta}
        user_parents = Parents(cells, attributes.theta)
    if parameters.types:
        # Types first: every driver's own weights are then shrunk toward their most probable type instead of
        # their group (held-out better for few trips and many: ``python -m benchmarks.types --new-drivers``);
        # groups are still fitted, for drivers without trips.
        assert population is not None
        progress.fitting("types: latent driver types by EM", 0.0)
        types = fit_types(
            graph, data, users, population, parameters, rng, lambda stage: progress.fitting(f"types: {stage}", 0.0)
        )
        fitted.types = types
        by_key = {f"t{k}": theta for k, theta in enumerate(types.theta)}
        fitted.thetas.update({("type", key): theta for key, theta in by_key.items()})
        user_parents = Parents(types.user_types, by_key)
    hierarchy = fit_hierarchical(
        graph, data, users, [t.group for t in split.train], strengths=parameters.strengths,
        population_l2=parameters.population_l2, max_iter=parameters.max_iter,
        strength_sample=parameters.strength_sample, rng=rng, fit_many=fit_many, progress=progress.fitting,
        population=population, user_steps=parameters.user_steps or None,
        group_steps=parameters.group_steps or None, user_parents=user_parents,
    )  # fmt: skip
    fitted.thetas[("population", "")] = hierarchy.population
    fitted.thetas.update({("group", str(k)): v for k, v in hierarchy.groups.items()})
    fitted.thetas.update({("user", str(k)): v for k, v in hierarchy.users.items()})
    fitted.strengths = {"group": hierarchy.group_strength, "user": hierarchy.user_strength}
    for trip in split.train:
        if fitted.types is not None:
            fitted.prior_of[trip.user] = f"type {fitted.types.user_types[trip.user]}"
        elif user_parents is not None and trip.user in user_parents.of:
            fitted.prior_of[trip.user] = f"attribute {user_parents.of[trip.user]}"
        else:
            fitted.prior_of[trip.user] = f"group {trip.group}"
    return fitted


def fit_listed_users(
    graph: TurnGraph,
    data: TripData,
    split: Split,
    inputs: TrainingInput,
    parameters: TrainingParameters,
    fit_many: RunMany,
    progress: _Progress,
) -> FittedLevels:
    """Scope "users": the listed users refitted toward their active prior rows (``refit_users``)."""
    thetas, prior_of = refit_users(
        graph, data, split.train, inputs.user_groups, inputs.active, fit_many, parameters.user_steps or None,
        progress.fitting, inputs.attributes,
    )  # fmt: skip
    return FittedLevels(thetas, {"user": active_user_strength(inputs.active)}, prior_of)


def _held_out_of(split: Split, fitted: FittedLevels, level: str, key: str) -> list[queries.TrainingTrip]:
    """The held-out trips a row is scored on: everyone's for the population, its members' for the others."""
    if level == "population":
        return split.held_out
    if level == "group":
        return [t for t in split.held_out if t.group == key]
    if level == "type":  # the drivers whose most probable type it is
        type_of = fitted.types.user_types if fitted.types is not None else {}
        return [t for t in split.held_out if type_of.get(t.user) == key]
    if level == "attribute":  # the drivers with this combination of levels
        attribute_of = fitted.attributes.user_keys if fitted.attributes is not None else {}
        return [t for t in split.held_out if attribute_of.get(t.user) == key]
    return [t for t in split.held_out if t.user == key]


def score(
    graph: TurnGraph, split: Split, fitted: FittedLevels, executor: Executor, progress: _Progress
) -> dict[RowKey, dict[str, Any]]:
    """Every fitted row's held-out metrics (``ScoreTask``), by row."""
    fastest = fastest_matches(graph, split.held_out)
    rows = list(fitted.thetas)
    tasks = []
    for level, key in rows:
        held = _held_out_of(split, fitted, level, key)
        tasks.append(
            ScoreTask(
                fitted.thetas[(level, key)],
                tuple(np.asarray(t.segment_path, dtype=np.int64) for t in held),
                tuple(fastest[t.trip_id] for t in held),
                fitted.thetas.get(("population", "")),
            )
        )
    progress.report(0.86, f"scoring held-out trips of {len(tasks)} weights rows")
    with executor.bind(graph, on_done=progress.scores_done) as run_many:
        return dict(zip(rows, run_many(tasks), strict=True))


def weights_rows(
    split: Split,
    fitted: FittedLevels,
    scores: dict[RowKey, dict[str, Any]],
    residuals: Residuals,
    prior_choice: PriorChoice | None,
    ending: EndingSoon | None = None,
) -> list[queries.NewWeights]:
    """The rows to store: θ, metrics (held-out scores, training trips, strengths, priors, the destination prior's
    choice on the population row) and where their residuals live."""
    type_of = fitted.types.user_types if fitted.types is not None else {}
    attribute_of = fitted.attributes.user_keys if fitted.attributes is not None else {}
    train_counts: dict[RowKey, int] = defaultdict(int)
    for trip in split.train:
        train_counts[("population", "")] += 1
        train_counts[("group", trip.group)] += 1
        train_counts[("user", trip.user)] += 1
        if trip.user in type_of:
            train_counts[("type", type_of[trip.user])] += 1
        if trip.user in attribute_of:
            train_counts[("attribute", attribute_of[trip.user])] += 1
    new = []
    for (level, key), metrics in scores.items():
        metrics["train_trips"] = train_counts[(level, key)]
        if level in fitted.strengths:
            metrics["shrinkage_strength"] = fitted.strengths[level]
        if level == "user" and key in fitted.prior_of:
            metrics["prior"] = fitted.prior_of[key]
        if level == "attribute" and fitted.attributes is not None:
            metrics.update(fitted.attributes.row_metrics(key))
        if level == "type" and fitted.types is not None:
            metrics["mixing_weight"] = fitted.types.mixing[key]
            metrics["drivers"] = sum(1 for t in type_of.values() if t == key)
        if level == "population" and prior_choice is not None:
            metrics.update(queries.prior_choice_metrics(prior_choice))
        if level == "population" and ending is not None:
            metrics.update(queries.ending_metrics(ending))
        carries = level == "population" and residuals.learned
        new.append(
            queries.NewWeights(
                level, key, [float(x) for x in fitted.thetas[(level, key)]], metrics,
                segment_rewards=residuals.values if carries else None, residuals_from=residuals.carrier_id,
            )
        )  # fmt: skip
    return new


def store(
    factory: sessionmaker[Session],
    network: Network,
    job_id: int,
    worker: str,
    graph: TurnGraph,
    new: list[queries.NewWeights],
    summary: dict[str, Any],
) -> dict[str, Any]:
    """Store the rows and activate them, and mark the job succeeded, in one transaction (refused when the job is
    no longer this worker's)."""
    with transaction(factory) as session:
        job = session.get(TrainingJob, job_id, with_for_update=True)
        if job is None or job.status != "running" or job.worker != worker:
            raise JobLostError(f"job {job_id} was taken from {worker} before it finished")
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
    return summary


def _train(
    factory: sessionmaker[Session],
    data_dir: Path,
    network: Network,
    job_id: int,
    scope: str,
    parameters: TrainingParameters,
    executor: Executor,
    report: Callable[[float, str | None], None],
    heartbeat: _Heartbeat,
) -> dict[str, Any]:
    """One run, stage by stage; its summary (also the job's result)."""
    if scope not in SCOPES:
        raise TrainingError(f"unknown scope {scope!r}: use one of {', '.join(SCOPES)}")
    progress = _Progress(report, heartbeat)
    report(0.01, f"loading network {network.name}")
    inputs = load(factory, data_dir, network, scope, parameters)
    split = split_by_time(inputs.trips, parameters)
    if not split.train:
        raise TrainingError("every trip was held out; nothing left to train on")
    # Learn from the paths without matching spurs (a step into a side street and straight back).
    paths = [clean_path(inputs.graph.network, np.asarray(t.segment_path, dtype=np.int64)) for t in split.train]
    data = trip_data(inputs.graph, paths)
    residuals, population = fit_residuals(inputs, data, scope, parameters, progress)
    graph = inputs.graph.with_segment_rewards(residuals.values)
    with executor.bind(graph, on_done=progress.fits_done) as fit_many:
        if scope == "all":
            fitted = fit_all_levels(graph, data, split, inputs, parameters, population, fit_many, progress)
        else:
            fitted = fit_listed_users(graph, data, split, inputs, parameters, fit_many, progress)
    heartbeat.check()
    scores = score(graph, split, fitted, executor, progress)
    heartbeat.check()
    # The destination prior's bandwidth and weight of a driver's own ends, chosen on held-out ends.
    if scope == "all":
        report(0.92, "choosing the destination prior (held-out trip ends)")
    choice = destination_prior_choice(graph, split.train + split.held_out) if scope == "all" else None
    ending = None
    if choice is not None:  # and how far the served best guess is pulled toward the car, on held-out trips
        report(0.94, "choosing how the best guess follows the trip's progress (held-out trips)")
        theta = fitted.thetas[("population", "")]
        ending = destination_ending(inputs.graph, theta, split.train + split.held_out, choice, parameters)
    new = weights_rows(split, fitted, scores, residuals, choice, ending)
    report(0.98, "storing and activating weights")
    summary: dict[str, Any] = {
        "weights": len(new),
        "users": sum(w.scope == "user" for w in new),
        "groups": sum(w.scope == "group" for w in new),
        "train_trips": len(split.train),
        "held_out_trips": len(split.held_out),
        "executor": executor.name,
        "population": next((w.metrics for w in new if w.scope == "population"), None),
    }
    if fitted.types is not None:
        summary["types"] = fitted.types.summary()
    if fitted.attributes is not None:
        summary["attributes"] = fitted.attributes.summary()
    summary = store(factory, network, job_id, heartbeat.worker, graph, new, summary)
    report(1.0, "done")
    return summary
