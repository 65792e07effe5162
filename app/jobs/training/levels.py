"""The fits beyond the hierarchy's own: latent driver types, attribute effects, and a users-only refit
toward each user's active prior row."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.db import queries
from app.jobs.training.parameters import AUTO_TYPES, TrainingError, TrainingParameters
from models.maxent.attributes import STRENGTHS as ATTRIBUTE_STRENGTHS
from models.maxent.attributes import AttributeEncoding, fit_attributes, missing_columns
from models.maxent.driver_types import driver_log_likelihoods, fit_driver_types, type_posterior
from models.maxent.graph import TurnGraph
from models.maxent.hierarchy import FitTask
from models.maxent.learning import TripData


@dataclass(frozen=True)
class DriverTypes:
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


def fit_types(
    graph: TurnGraph,
    data: TripData,
    users: list[str],
    population: np.ndarray,
    parameters: TrainingParameters,
    rng: np.random.Generator,
    progress: Callable[[str], None] | None = None,
) -> DriverTypes:
    """EM over the training trips' drivers (``models.maxent.driver_types``), K given or chosen by BIC."""
    mixture, bic, names = fit_driver_types(
        graph, data, users, parameters.types, rng, population=population, max_types=AUTO_TYPES, progress=progress
    )
    keys = [f"t{k}" for k in range(mixture.n_types)]
    return DriverTypes(
        theta=mixture.theta,
        mixing={key: round(float(np.exp(w)), 6) for key, w in zip(keys, mixture.log_weights, strict=True)},
        posterior={
            str(user): [round(float(p), 6) for p in mixture.responsibilities[u]] for u, user in enumerate(names)
        },
        user_types={str(user): keys[int(mixture.labels[u])] for u, user in enumerate(names)},
        bic={int(k): float(v) for k, v in bic.items()},
    )


@dataclass(frozen=True)
class AttributeModel:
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


def fit_attribute_model(
    graph: TurnGraph,
    data: TripData,
    train: list[queries.TrainingTrip],
    known: dict[str, dict[str, Any]],
    population: np.ndarray,
    parameters: TrainingParameters,
) -> AttributeModel:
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
    return AttributeModel(fitted.encoding, fitted.theta, fitted.key_of, fitted.strength, fitted.scores, effects)


def active_user_strength(active: dict[tuple[str, str], Any]) -> float:
    """The user shrinkage strength the last full training chose (16 trips if there was none)."""
    for (level, _), row in active.items():
        if level == "user" and "shrinkage_strength" in row.metrics:
            return float(row.metrics["shrinkage_strength"])
    return 16.0


def refit_users(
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
    strength = active_user_strength(active)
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
