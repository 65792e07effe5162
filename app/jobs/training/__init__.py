"""Training: the job that turns stored trips into versioned weights rows (``pipeline``), what it may be told
(``parameters``), the fits beyond the hierarchy (``levels``) and the held-out scoring (``scoring``)."""

from app.jobs.training.parameters import (
    AUTO_TYPES,
    MAX_TYPES,
    SCOPES,
    JobLostError,
    Split,
    TrainingError,
    TrainingParameters,
    split_by_time,
)
from app.jobs.training.pipeline import destination_prior_choice, run_job
from app.jobs.training.scoring import ScoreTask

__all__ = [
    "AUTO_TYPES", "MAX_TYPES", "SCOPES", "JobLostError", "ScoreTask", "Split", "TrainingError", "TrainingParameters",
    "destination_prior_choice", "run_job", "split_by_time",
]  # fmt: skip
