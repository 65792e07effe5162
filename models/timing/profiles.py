"""Speed profiles: the expected time to drive each whole segment in each time band, learned from traversals.

Two parts, each a product of factors estimated from the data and shrunk toward 1 by how much data there is
(a ratio estimator with ``strength`` pseudo-traversals at the prior):

moving time    posted_s · F[class, band] · G[segment]
    ``posted_s``: the free-flow time (posted speed, else the class default); F: how much slower than posted the
    class drives in the band (shrunk toward the class's all-band factor, that toward 1); G: how much slower
    this segment is than its class in the bands it was seen in (shrunk toward 1).
standing time  S[control, band] · H[segment]
    S: the mean standing per traversal of segments ending at that kind of junction (none, signals, stop or
    give way) in the band (shrunk toward the control's all-band mean, that toward the overall mean); H: this
    segment's ratio to it (shrunk toward 1).

A segment seen ``n`` times moves ``n / (n + segment_strength)`` of the way from its class's estimate to its
own; a class-band group with no traversal keeps the class's all-band factor; an unseen class keeps posted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.network.roads import CONTROL_GIVE_WAY, CONTROL_SIGNALS, CONTROL_STOP
from models.timing.bands import TimeBands
from models.timing.traversals import Traversals

#: junction kinds for standing time: 0 none, 1 traffic signals, 2 stop or give way
N_CONTROL_KINDS = 3


def control_kind(end_control: NDArray[np.integer]) -> NDArray[np.int64]:
    """(m,) 1 where the segment ends at traffic signals, 2 at a stop or give-way sign, else 0."""
    kind = np.zeros(end_control.shape[0], dtype=np.int64)
    kind[(end_control & (CONTROL_STOP | CONTROL_GIVE_WAY)) != 0] = 2
    kind[(end_control & CONTROL_SIGNALS) != 0] = 1
    return kind


@dataclass(frozen=True, eq=False)
class SpeedProfile:
    """``moving_s``, ``standing_s`` (m, B): expected time per whole segment and band; ``traversals`` (m,):
    how many traversals of each segment it learned from; ``class_factor`` (n_classes, B): F."""

    bands: TimeBands
    moving_s: NDArray[np.float64]
    standing_s: NDArray[np.float64]
    traversals: NDArray[np.int64]
    class_factor: NDArray[np.float64]
    segment_strength: float
    group_strength: float

    def __post_init__(self) -> None:
        m, n_bands = self.moving_s.shape
        if self.standing_s.shape != (m, n_bands) or n_bands != self.bands.n_bands or self.traversals.shape != (m,):
            raise ValueError("moving_s, standing_s must be (m, n_bands) and traversals (m,)")
        for array in (self.moving_s, self.standing_s, self.traversals, self.class_factor):
            array.setflags(write=False)

    @property
    def n_segments(self) -> int:
        return int(self.moving_s.shape[0])

    def time_s(self, band: int) -> NDArray[np.float64]:
        """(m,) expected seconds to drive each whole segment in ``band``, standing included."""
        return self.moving_s[:, band] + self.standing_s[:, band]

    def arrays(self) -> dict[str, NDArray]:
        return {
            "moving_s": np.asarray(self.moving_s),
            "standing_s": np.asarray(self.standing_s),
            "traversals": np.asarray(self.traversals),
            "class_factor": np.asarray(self.class_factor),
        }


def _ratio(observed: NDArray, prior: NDArray, count: NDArray, strength: float, toward: NDArray) -> NDArray:
    """(Σ observed + s·mean prior·toward) / (Σ prior + s·mean prior): a ratio shrunk toward ``toward``."""
    mean_prior = np.where(count > 0, prior / np.maximum(count, 1), 0.0)
    denominator = prior + strength * mean_prior
    return np.where(
        denominator > 0, (observed + strength * mean_prior * toward) / np.where(denominator > 0, denominator, 1), toward
    )


def fit_speed_profile(
    posted_s: NDArray[np.float64],
    road_class: NDArray[np.integer],
    end_control: NDArray[np.integer],
    traversals: Traversals,
    bands: TimeBands,
    *,
    n_classes: int,
    segment_strength: float = 5.0,
    group_strength: float = 20.0,
) -> SpeedProfile:
    """Learn a ``SpeedProfile`` (module docstring) from plausible traversals of whole segments.

    ``posted_s``, ``road_class``, ``end_control``: (m,) per segment; ``traversals``: k observations.
    """
    m, n_bands = posted_s.shape[0], bands.n_bands
    s = traversals.segment
    band = bands.of(traversals.entered_at)
    seen = band >= 0
    s, band = s[seen], band[seen]
    standing = traversals.standing_s[seen]
    moving = traversals.duration_s[seen] - standing
    prior = posted_s[s]
    klass = road_class[s].astype(np.int64)

    def sums(keys: NDArray[np.int64], size: int, values: NDArray) -> NDArray:
        return np.bincount(keys, weights=values, minlength=size)

    ones = np.ones(s.shape[0])
    # Moving time: class factor, class-band factor, segment factor.
    class_factor = _ratio(
        sums(klass, n_classes, moving),
        sums(klass, n_classes, prior),
        sums(klass, n_classes, ones),
        group_strength,
        np.ones(n_classes),
    )
    cb = klass * n_bands + band
    factor_cb = _ratio(
        sums(cb, n_classes * n_bands, moving),
        sums(cb, n_classes * n_bands, prior),
        sums(cb, n_classes * n_bands, ones),
        group_strength,
        np.repeat(class_factor, n_bands),
    ).reshape(n_classes, n_bands)
    expected = prior * factor_cb[klass, band]
    segment_factor = _ratio(sums(s, m, moving), sums(s, m, expected), sums(s, m, ones), segment_strength, np.ones(m))
    moving_s = posted_s[:, None] * factor_cb[road_class.astype(np.int64)] * segment_factor[:, None]

    # Standing time: control kind, control-band, segment.
    kind_of_segment = control_kind(np.asarray(end_control))
    kind = kind_of_segment[s]
    overall = float(standing.mean()) if standing.shape[0] else 0.0
    count_k = sums(kind, N_CONTROL_KINDS, ones)
    mean_k = (sums(kind, N_CONTROL_KINDS, standing) + group_strength * overall) / (count_k + group_strength)
    kb = kind * n_bands + band
    count_kb = sums(kb, N_CONTROL_KINDS * n_bands, ones)
    mean_kb = (sums(kb, N_CONTROL_KINDS * n_bands, standing) + group_strength * np.repeat(mean_k, n_bands)) / (
        count_kb + group_strength
    )
    mean_kb = mean_kb.reshape(N_CONTROL_KINDS, n_bands)
    expected_standing = mean_kb[kind, band]
    standing_factor = _ratio(
        sums(s, m, standing), sums(s, m, expected_standing), sums(s, m, ones), segment_strength, np.ones(m)
    )
    standing_s = mean_kb[kind_of_segment] * standing_factor[:, None]
    return SpeedProfile(
        bands=bands,
        moving_s=moving_s,
        standing_s=standing_s,
        traversals=np.bincount(s, minlength=m).astype(np.int64),
        class_factor=factor_cb,
        segment_strength=segment_strength,
        group_strength=group_strength,
    )
