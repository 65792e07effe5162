"""Departure time bands: the context a travel time depends on (seed section 5.1, "time of day").

A band is a (day type, local hour range) pair; band ``b`` of ``TimeBands`` is
``day_type * n_hour_bands + hour_band``. Day types: 0 weekday, 1 weekend (Saturday, Sunday).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from itertools import pairwise
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import numpy as np
from numpy.typing import ArrayLike, NDArray

from models.errors import ProcabError

#: local hours where the bands start: night, morning peak, midday, evening peak, late evening
HOUR_EDGES: tuple[int, ...] = (0, 6, 10, 16, 20)
HOUR_NAMES: tuple[str, ...] = ("night", "morning", "midday", "evening", "late")
DAY_TYPES: tuple[str, ...] = ("weekday", "weekend")


class TimeZoneError(ProcabError):
    """An unknown IANA time zone name."""


def time_zone(name: str) -> ZoneInfo:
    """The IANA zone ``name`` (e.g. ``Europe/Lisbon``); raises ``TimeZoneError`` when unknown."""
    try:
        return ZoneInfo(name)
    except (ZoneInfoNotFoundError, ValueError) as exc:
        raise TimeZoneError(f"unknown time zone {name!r} (an IANA name such as Europe/Lisbon or UTC)") from exc


@dataclass(frozen=True)
class TimeBands:
    """Local-time bands in ``timezone`` (an IANA name); ``hour_edges`` are the first hours of the bands."""

    timezone: str = "UTC"
    hour_edges: tuple[int, ...] = HOUR_EDGES

    def __post_init__(self) -> None:
        time_zone(self.timezone)
        edges = self.hour_edges
        if not edges or edges[0] != 0 or any(b <= a for a, b in pairwise(edges)) or edges[-1] >= 24:
            raise ValueError("hour_edges must start at 0 and rise strictly below 24")

    @property
    def n_bands(self) -> int:
        return len(self.hour_edges) * len(DAY_TYPES)

    @property
    def names(self) -> tuple[str, ...]:
        """``weekday morning`` etc., one per band, in band order."""
        hours = HOUR_NAMES if len(self.hour_edges) == len(HOUR_NAMES) else tuple(f"from {h}h" for h in self.hour_edges)
        return tuple(f"{day} {hour}" for day in DAY_TYPES for hour in hours)

    def of(self, epoch_s: ArrayLike) -> NDArray[np.int64]:
        """(n,) band of each epoch second (UTC) in local time; NaN times get band −1."""
        t = np.atleast_1d(np.asarray(epoch_s, dtype=np.float64))
        out = np.full(t.shape, -1, dtype=np.int64)
        finite = np.isfinite(t)
        if not finite.any():
            return out
        zone = time_zone(self.timezone)
        # Offsets are whole quarter hours and change a few times a year: convert each quarter hour once.
        quarters = np.floor(t[finite] / 900.0)
        unique, inverse = np.unique(quarters, return_inverse=True)
        local = [datetime.fromtimestamp(q * 900.0, zone) for q in unique]
        hour = np.array([d.hour for d in local])[inverse]
        weekend = np.array([d.weekday() >= 5 for d in local], dtype=np.int64)[inverse]
        hour_band = np.searchsorted(np.array(self.hour_edges), hour, side="right") - 1
        out[finite] = weekend * len(self.hour_edges) + hour_band
        return out

    def band(self, epoch_s: float) -> int:
        """The band of one epoch second."""
        return int(self.of([epoch_s])[0])
