from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from tests.app.seed import seed_drivers


@dataclass
class TrainingSetup:
    url: str
    factory: object
    data_dir: Path
    network_id: int
    population: np.ndarray
    drivers: list


@pytest.fixture
def training_setup(database, tmp_path):
    """A migrated database holding a small synthetic city and 2 groups × 2 drivers × 10 simulated trips."""
    url, factory = database
    _, _, population, drivers, network_id = seed_drivers(
        factory, tmp_path, np.random.default_rng(12), segments=1500, trips_per_user=10
    )
    return TrainingSetup(url, factory, tmp_path, network_id, population, drivers)
