"""What a training job may be told, and how its trips are split into training and held-out ones."""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from typing import Any

from app.db import queries
from models.errors import ProcabError
from models.maxent.hierarchy import MEMBER_STRENGTHS, STRENGTH_SAMPLE
from models.maxent.residuals import RESIDUAL_STRENGTH

SCOPES = ("all", "users")
#: the most latent driver types a training may be asked for ("auto" tries 1 … AUTO_TYPES)
MAX_TYPES = 20
AUTO_TYPES = 5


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


@dataclass(frozen=True)
class Split:
    """A run's trips: those it trains on and those it scores on."""

    train: list[queries.TrainingTrip]
    held_out: list[queries.TrainingTrip]


def split_by_time(trips: list[queries.TrainingTrip], parameters: TrainingParameters) -> Split:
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
    return Split(train, held_out)
