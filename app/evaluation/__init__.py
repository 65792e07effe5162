"""``procab evaluate``: train every model on one part of the trips, score them on the rest, write a report.

Trips come from a GPS file (map-matched here) or from planted drivers with known weights (either generator
of ``models.evaluation.drivers``). The split is by time (the earliest share trains), by user, or at random, all
seeded. The report has the seed's tables — route prediction (Table 2), Markov models by destination grid
against travel time and MaxEnt (Table 3), destination error against the share of the trip seen (Fig. 4) —
as ``report.md``, every number in ``metrics.json``, and PNG plots.
"""

from app.evaluation.common import (
    DEFAULT_MODELS,
    GENERATORS,
    MODELS,
    POPULATIONS,
    SPLITS,
    EvaluationConfig,
    EvaluationError,
    EvaluationTrip,
)
from app.evaluation.data import labelled, planted_trips, split_trips, trips_from_traces
from app.evaluation.report import write_report
from app.evaluation.run import evaluate

__all__ = [
    "DEFAULT_MODELS",
    "GENERATORS",
    "MODELS",
    "POPULATIONS",
    "SPLITS",
    "EvaluationConfig",
    "EvaluationError",
    "EvaluationTrip",
    "evaluate",
    "labelled",
    "planted_trips",
    "split_trips",
    "trips_from_traces",
    "write_report",
]
