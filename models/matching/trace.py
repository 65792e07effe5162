"""A GPS trace: what every reader produces and the map matcher consumes."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True, eq=False)
class Trace:
    """``points`` (n, 3): [lon, lat, t] with t in epoch seconds (NaN when the source has no times);
    ``tags``: what the source says about the trip besides (e.g. the Porto data's CALL_TYPE)."""

    trip: str
    points: NDArray[np.float64]
    user: str | None = None
    tags: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError("points must have shape (n, 3)")

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])
