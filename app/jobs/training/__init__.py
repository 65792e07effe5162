"""Training: the job that turns stored trips into versioned weights rows (``pipeline``), what it may be told
(``parameters``), the fits beyond the hierarchy (``levels``) and the held-out scoring (``scoring``)."""

from app.jobs.training.parameters import JobLostError, TrainingError, TrainingParameters, split_by_time
from app.jobs.training.pipeline import run_job

__all__ = ["JobLostError", "TrainingError", "TrainingParameters", "run_job", "split_by_time"]
