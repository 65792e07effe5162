"""Weights rows: storing and activating a run, which row serves a user, the destination prior's choice."""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import and_, bindparam, delete, func, or_, select
from sqlalchemy.orm import Session

from app.db.base import utc_now
from app.db.queries.common import NotFoundError
from app.db.tables import (
    ActiveWeights,
    Network,
    User,
    Weights,
)
from models.maxent.attributes import NO_LEVELS, AttributeEncoding
from models.maxent.destinations import PriorChoice
from models.maxent.progress import EndingSoon


@dataclass(frozen=True)
class NewWeights:
    scope: str
    scope_key: str
    theta: list[float]
    metrics: dict[str, Any]
    #: (m,) per-segment residuals this row carries (the population row of a run with residuals)
    segment_rewards: NDArray[np.float64] | None = None
    #: the stored row whose residuals θ was fitted on top of (in a run whose own row carries residuals, every
    #: other row of the run was fitted on top of that one: ``store_and_activate`` points them at it)
    residuals_from: int | None = None


def store_and_activate(
    session: Session,
    *,
    network: Network,
    job_id: int | None,
    feature_names: Sequence[str],
    feature_set_version: int,
    weights: Sequence[NewWeights],
) -> list[Weights]:
    """Insert a training run's weights rows and make them the active ones, in the caller's transaction (so
    either all of them serve or none do)."""
    rows = [
        Weights(
            network_id=network.id,
            scope=w.scope,
            scope_key=w.scope_key,
            feature_set_version=feature_set_version,
            feature_names=list(feature_names),
            theta=[float(x) for x in w.theta],
            metrics=w.metrics,
            job_id=job_id,
            segment_rewards=None if w.segment_rewards is None else np.asarray(w.segment_rewards, "<f8").tobytes(),
            residuals_from=w.residuals_from,
        )
        for w in weights
    ]
    # A full run (it has a population row) replaces the last full run's types and attribute combinations,
    # whatever their number: none of them may outlive the population their weights were fitted beside.
    if any(w.scope == "population" for w in weights):
        session.execute(
            delete(ActiveWeights).where(
                ActiveWeights.network_id == network.id, ActiveWeights.scope.in_(("type", "attribute"))
            )
        )
    session.add_all(rows)
    session.flush()
    carrier = next((row.id for row, w in zip(rows, weights, strict=True) if w.segment_rewards is not None), None)
    if carrier is not None:
        for row, w in zip(rows, weights, strict=True):
            if w.segment_rewards is None:
                row.residuals_from = carrier
    for row in rows:
        _point_at(session, row)
    session.flush()
    return rows


def segment_rewards_of(session: Session, row: Weights) -> NDArray[np.float64] | None:
    """(m,) the per-segment residuals a weights row's θ goes with: its own, or those of the row it names;
    None for a row fitted without residuals."""
    carrier = row if row.segment_rewards is not None else None
    if carrier is None and row.residuals_from is not None:
        carrier = session.get(Weights, row.residuals_from)
    if carrier is None or carrier.segment_rewards is None:
        return None
    return np.frombuffer(carrier.segment_rewards, dtype="<f8").astype(np.float64)


def _point_at(session: Session, row: Weights) -> None:
    pointer = session.get(ActiveWeights, (row.network_id, row.scope, row.scope_key))
    if pointer is None:
        session.add(
            ActiveWeights(network_id=row.network_id, scope=row.scope, scope_key=row.scope_key, weights_id=row.id)
        )
    else:
        pointer.weights_id = row.id
        pointer.activated_at = utc_now()


def activate_weights(session: Session, *, weights_id: int) -> Weights:
    """Make one stored weights row the active one for its scope (a rollback to an earlier training)."""
    row = session.get(Weights, weights_id)
    if row is None:
        raise NotFoundError(f"weights {weights_id} do not exist")
    _point_at(session, row)
    session.flush()
    return row


def active_weights(session: Session, *, network_id: int) -> dict[tuple[str, str], Weights]:
    """(scope, key) → the active row, for one network."""
    query = (
        select(ActiveWeights.scope, ActiveWeights.scope_key, Weights)
        .join(Weights, Weights.id == ActiveWeights.weights_id)
        .where(ActiveWeights.network_id == network_id)
    )
    return {(scope, key): row for scope, key, row in session.execute(query)}


def list_weights(session: Session, *, network_id: int | None = None, limit: int = 100) -> list[tuple[Weights, bool]]:
    """Newest weights rows first, each with whether it is active."""
    query = select(Weights).order_by(Weights.id.desc()).limit(limit)
    if network_id is not None:
        query = query.where(Weights.network_id == network_id)
    active_ids = set(session.scalars(select(ActiveWeights.weights_id)))
    return [(row, row.id in active_ids) for row in session.scalars(query)]


def count_active_weights(session: Session, *, network_id: int) -> int:
    """How many weights rows serve some scope of a network (what a serving cache could ever hold of it)."""
    return int(
        session.scalar(select(func.count()).select_from(ActiveWeights).where(ActiveWeights.network_id == network_id))
        or 0
    )


#: attribute encodings of weights rows by id (rows never change: a training inserts new ones)
_ENCODINGS: dict[int, AttributeEncoding] = {}
_ENCODINGS_KEPT = 64
_ENCODINGS_LOCK = threading.Lock()


def _attribute_key(session: Session, weights_id: int, user: str) -> str | None:
    """The level combination a user's stored attributes fall in, under the encoding of the attribute row
    ``weights_id`` (every attribute row of a run shares it); None without attributes it knows."""
    attributes = session.scalar(select(User.attributes).where(User.external_id == user))
    if not attributes:
        return None
    with _ENCODINGS_LOCK:
        encoding = _ENCODINGS.get(weights_id)
    if encoding is None:
        row = session.get(Weights, weights_id)
        if row is None or "encoding" not in (row.metrics or {}):
            return None
        encoding = AttributeEncoding.from_json(row.metrics["encoding"])
        with _ENCODINGS_LOCK:
            while len(_ENCODINGS) >= _ENCODINGS_KEPT:
                _ENCODINGS.pop(next(iter(_ENCODINGS)))
            _ENCODINGS[weights_id] = encoding
    key = encoding.key(attributes)
    return None if key == NO_LEVELS else key


_USER_GROUP = select(
    func.coalesce(select(User.group_key).where(User.external_id == bindparam("user")).scalar_subquery(), "default")
).scalar_subquery()
_WEIGHTS_FOR_USER = select(ActiveWeights.scope, ActiveWeights.scope_key, ActiveWeights.weights_id).where(
    ActiveWeights.network_id == bindparam("network_id"),
    or_(
        ActiveWeights.scope == "population",
        ActiveWeights.scope == "attribute",
        and_(ActiveWeights.scope == "user", ActiveWeights.scope_key == bindparam("user")),
        and_(ActiveWeights.scope == "group", ActiveWeights.scope_key == _USER_GROUP),
    ),
)
_WEIGHTS_FOR_NOBODY = select(ActiveWeights.scope, ActiveWeights.scope_key, ActiveWeights.weights_id).where(
    ActiveWeights.network_id == bindparam("network_id"),
    or_(
        ActiveWeights.scope == "population",
        and_(ActiveWeights.scope == "group", ActiveWeights.scope_key == "default"),
    ),
)


def active_weights_id_for_user(session: Session, *, network_id: int, user: str | None) -> tuple[int, str, str]:
    """(weights id, scope, key) of the active weights that serve a user: theirs, else those of the combination
    of attributes they have (``models.maxent.attributes``, when a training learned attributes), else their group's,
    else the population's — one indexed query (and one more for a user without their own row on a network
    with attribute rows), so serving can check it on every request. A user unknown to the database is served
    from the default group, then the population."""
    if user is None:
        rows = session.execute(_WEIGHTS_FOR_NOBODY, {"network_id": network_id}).all()
    else:
        rows = session.execute(_WEIGHTS_FOR_USER, {"network_id": network_id, "user": user}).all()
    found = {scope: (weights_id, scope, key) for scope, key, weights_id in rows if scope != "attribute"}
    combinations = {key: weights_id for scope, key, weights_id in rows if scope == "attribute"}
    if "user" not in found and combinations and user is not None:
        key = _attribute_key(session, next(iter(combinations.values())), user)
        if key is not None and key in combinations:
            return combinations[key], "attribute", key
    for scope in ("user", "group", "population"):
        if scope in found:
            return found[scope]
    raise NotFoundError("no trained weights for this network yet (run `procab train`)")


#: the metrics of a population row that carry the destination prior's ``PriorChoice``: the kernel bandwidth (m)
#: and how much a driver's own past trip ends count (a number of trips; null for ∞, everyone's ends alone)
BANDWIDTH_METRIC = "destination_bandwidth_m"
USER_TRUST_METRIC = "destination_user_trust_trips"
PRIOR_HELD_OUT_METRIC = "destination_prior_held_out"


def prior_choice_metrics(choice: PriorChoice) -> dict[str, Any]:
    """The population row's metrics that store ``choice`` (JSON: ∞ as null)."""
    trust = choice.user_trust_trips
    return {
        BANDWIDTH_METRIC: choice.bandwidth_m,
        USER_TRUST_METRIC: trust if math.isfinite(trust) else None,
        PRIOR_HELD_OUT_METRIC: dict(choice.held_out),
    }


def destination_prior_choice(session: Session, *, network_id: int) -> PriorChoice:
    """The destination prior's ``PriorChoice`` the active population row's training made; the defaults where the
    row has none (trained before the choice was made) or no row is active."""
    metrics = session.scalar(
        select(Weights.metrics)
        .join(ActiveWeights, ActiveWeights.weights_id == Weights.id)
        .where(ActiveWeights.network_id == network_id, ActiveWeights.scope == "population")
    )
    metrics = metrics or {}
    default = PriorChoice()
    trust = metrics.get(USER_TRUST_METRIC, default.user_trust_trips)
    return PriorChoice(
        float(metrics.get(BANDWIDTH_METRIC, default.bandwidth_m)), math.inf if trust is None else float(trust)
    )


#: the metrics of a population row that carry the served best guess's ``EndingSoon``: the stretch (m), q(d) on
#: ``models.maxent.progress.DRIVEN_GRID_M``, and each candidate stretch's held-out worst ratio to the current
#: position with its bound
ENDING_STRETCH_METRIC = "destination_ending_stretch_m"
ENDING_TABLE_METRIC = "destination_ending_table"
ENDING_HELD_OUT_METRIC = "destination_ending_held_out"


def ending_metrics(ending: EndingSoon) -> dict[str, Any]:
    """The population row's metrics that store ``ending``."""
    return {
        ENDING_STRETCH_METRIC: ending.stretch_m,
        ENDING_TABLE_METRIC: list(ending.table),
        ENDING_HELD_OUT_METRIC: dict(ending.held_out),
    }


def destination_ending(session: Session, *, network_id: int) -> EndingSoon | None:
    """The ``EndingSoon`` the active population row's training chose; None where the row has none (trained
    before it was chosen: the best guess is then the posterior's median, unpulled) or no row is active."""
    metrics = session.scalar(
        select(Weights.metrics)
        .join(ActiveWeights, ActiveWeights.weights_id == Weights.id)
        .where(ActiveWeights.network_id == network_id, ActiveWeights.scope == "population")
    )
    metrics = metrics or {}
    if ENDING_STRETCH_METRIC not in metrics or ENDING_TABLE_METRIC not in metrics:
        return None
    try:
        return EndingSoon(float(metrics[ENDING_STRETCH_METRIC]), tuple(float(v) for v in metrics[ENDING_TABLE_METRIC]))
    except (TypeError, ValueError):  # written by another version: serve the plain median
        return None


def weights_for_user(session: Session, *, network_id: int, user: str | None) -> tuple[Weights, str]:
    """The active weights row that serves a user, and the scope it comes from (see
    ``active_weights_id_for_user``)."""
    weights_id, scope, _ = active_weights_id_for_user(session, network_id=network_id, user=user)
    row = session.get(Weights, weights_id)
    assert row is not None
    return row, scope
