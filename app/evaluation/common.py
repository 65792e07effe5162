"""What ``procab evaluate`` is told and what it keeps: the models, splits and generators it knows, a trip as
it evaluates one, and the finished evaluation."""

from __future__ import annotations

from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.errors import ProcabError
from models.evaluation.metrics import TRIP_FRACTIONS
from models.evaluation.personal import DriverSignal
from models.evaluation.scores import DestinationScores, RouteScores
from models.timing.scoring import (
    DurationScores,
)
from models.timing.traversals import Traversals

SPLITS = ("time", "user", "random")
#: the models ``evaluate`` can run ("markov" is the route and the destination models; planted runs add the oracle).
#: The trivial answers — fastest route, current position, dead reckoning — are rows of every report.
MODELS = (
    "fastest",
    "shortest",
    "markov",
    "boltzmann",
    "max-margin",
    "maxent",
    "maxent-features",
    "maxent-user",
    "predestination",
    "maxent-progress",
    "mlp",
    "maxent-types",
    "maxent-attributes",
)
#: what runs unless ``models`` says otherwise: types (EM, several fits per K) and attributes (drivers with
#: attributes) are asked for by name, or come with the planted populations that plant them
DEFAULT_MODELS = MODELS[:-2]
GENERATORS = ("maxent", "noisy_cost")
#: planted populations: demographic groups given to the models; latent types (groups hidden: every trip's group
#: is "default"); drivers whose age and vehicle drive their weights (``planted_attribute_drivers``)
POPULATIONS = ("groups", "types", "attributes")
#: the newest timed training trips whose cut cases calibrate the trip-duration predictions
CALIBRATION_TRIPS = 200
Say = Callable[[str], None]
#: (share of the work done, what is being done) — a progress bar's feed (``app.cli.common.Progress``)
OnProgress = Callable[[float, str], None]


class EvaluationError(ProcabError):
    """The evaluation cannot run as asked (too few trips, no times for a time split, …)."""


@dataclass(frozen=True)
class EvaluationTrip:
    """One trip to train or test on: its segment path, driver, group and start time (epoch s; NaN if none)."""

    trip: str
    path: NDArray[np.int64]
    user: Hashable
    group: Hashable
    start: float
    #: for timed GPS trips: the fixes' times and positions along ``path`` (n,), and the whole segments' times
    times: NDArray[np.float64] | None = None
    positions: NDArray[np.float64] | None = None
    traversals: Traversals | None = None
    #: the driver's attributes (``users import`` columns; planted: age and vehicle)
    attributes: dict[str, Any] | None = None


@dataclass(frozen=True)
class EvaluationConfig:
    """What the evaluation trains and how it scores."""

    split: str = "time"
    seed: int = 0
    test_share: float = 0.2
    #: destination grids (cells a side) of the Markov route models, as the seed's Table 3
    markov_grids: tuple[int, ...] = (1, 3, 5, 10, 30)
    predestination_cell_m: float = 1000.0
    #: training trips the two learned-cost baselines see (each costs a tree search per trip and step)
    baseline_trips: int = 150
    #: users with at least this many training trips are summarised apart (per-user against population)
    frequent_user_trips: int = 20
    #: the per-driver signal test (``models.evaluation.personal``) over drivers with at least this many training
    #: trips and a test trip (0: no test), at most ``signal_drivers`` of them (None: all)
    signal_min_trips: int = 10
    signal_drivers: int | None = None
    fractions: tuple[float, ...] = TRIP_FRACTIONS
    models: tuple[str, ...] = DEFAULT_MODELS
    #: remove one-segment matching spurs from the training paths (``models.matching.cleaning``)
    clean: bool = True
    #: timed trips: score their total time from these shares of it (``models.timing.scoring``), local time here
    duration_fractions: tuple[float, ...] = (0.25, 0.5, 0.75)
    timezone: str = "UTC"

    def __post_init__(self) -> None:
        unknown = sorted(set(self.models) - set(MODELS))
        if unknown:
            raise EvaluationError(f"unknown models {', '.join(unknown)}: choose from {', '.join(MODELS)}")
        if not self.models:
            raise EvaluationError("name at least one model to evaluate")
        if self.signal_min_trips < 0 or (self.signal_drivers is not None and self.signal_drivers < 1):
            raise EvaluationError("the signal test needs a non-negative trip count and at least one driver")


# ---- trips -------------------------------------------------------------------------------------------------


@dataclass
class Evaluation:
    """Everything the report shows: per model, per-trip scores; how long each model took."""

    meta: dict[str, Any]
    routes: list[RouteScores] = field(default_factory=list)
    destinations: list[DestinationScores] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    frequent: NDArray[np.bool_] | None = None  # test trips of users with many training trips
    fitted: dict[str, Any] = field(default_factory=dict)
    durations: dict[float, DurationScores] = field(default_factory=dict)  # by share of the trip seen
    signal: DriverSignal | None = None  # the per-driver signal test, when drivers qualified
    dropoffs: list[dict[str, Any]] = field(default_factory=list)  # its drop-off habits rows
