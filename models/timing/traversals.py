"""How long each whole segment of a matched, timed trace took, with the time standing still apart.

A matched piece gives every kept GPS fix a position along its segment path (metres from the path's start);
with the fixes' times that is a curve position(t), rising or flat. Points the matcher skipped as standing
still (within 2σ of the fix before) stretch the flat part to their time. A segment's traversal starts when
the curve first reaches the segment's start and ends when it first reaches its end; its standing time is
the time in the curve's flat stretches (slower than ``standing_mps``) inside it. Only segments wholly
between the piece's first and last fix count: the ends of a trip are partial.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

#: slower than this between two fixes is standing (a queue, a red light), not driving
STANDING_MPS = 1.0
#: a traversal with more standing time than this is a stop for something else (a passenger, a delivery)
MAX_STANDING_S = 180.0
#: faster than this through a segment is a matching artefact
MAX_SPEED_MPS = 50.0
#: how fast a car creeps between stands in a slow stretch (its standing time is the rest of the stretch)
CREEP_MPS = 10.0
#: a fix the matcher skipped within this of the kept fix before it is the car standing there
STILL_M = 25.0


@dataclass(frozen=True, eq=False)
class Traversals:
    """(k,) arrays, one entry per observed traversal of a whole segment."""

    segment: NDArray[np.int64]
    entered_at: NDArray[np.float64]  # epoch seconds
    duration_s: NDArray[np.float64]  # entering to leaving, standing included
    standing_s: NDArray[np.float64]
    trip: NDArray[np.int64]  # which trace (caller's numbering) it came from

    @property
    def n(self) -> int:
        return int(self.segment.shape[0])

    def subset(self, keep: NDArray[np.bool_]) -> Traversals:
        """The traversals where ``keep`` (k,) holds."""
        return Traversals(*(getattr(self, name)[keep] for name in Traversals.__dataclass_fields__))

    @staticmethod
    def concatenate(parts: list[Traversals]) -> Traversals:
        if not parts:
            empty = np.zeros(0)
            return Traversals(empty.astype(np.int64), empty, empty, empty, empty.astype(np.int64))
        return Traversals(
            *(np.concatenate([getattr(p, name) for p in parts]) for name in Traversals.__dataclass_fields__)
        )


def path_positions(
    length_m: NDArray[np.float64],
    segments: NDArray[np.int64],
    point_segment: NDArray[np.int64],
    point_offset: NDArray[np.float64],
) -> NDArray[np.float64]:
    """(n,) metres along the path ``segments`` (p,) of fixes on it, in trace order: each fix's segment is
    found at or after the previous fix's place in the path (a path may pass a segment twice); never
    decreasing (a fix drifting back stays where the car was); NaN for a fix whose segment is not ahead."""
    starts = np.concatenate([[0.0], np.cumsum(length_m[segments])])
    out = np.full(point_segment.shape[0], np.nan)
    at = 0
    for i, (segment, offset) in enumerate(zip(point_segment.tolist(), point_offset.tolist(), strict=True)):
        k = at
        while k < segments.shape[0] and segments[k] != segment:
            k += 1
        if k == segments.shape[0]:
            continue
        at = k
        out[i] = starts[k] + min(max(offset, 0.0), float(length_m[segment]))
    seen = ~np.isnan(out)
    out[seen] = np.maximum.accumulate(out[seen])
    return out


def piece_traversals(
    length_m: NDArray[np.float64],
    segments: NDArray[np.int64],
    position_m: NDArray[np.float64],
    time_s: NDArray[np.float64],
    *,
    trip: int = 0,
    standing_mps: float = STANDING_MPS,
) -> Traversals:
    """Traversals of the whole segments of one piece.

    ``segments`` (p,): the piece's path; ``position_m`` (n,) and ``time_s`` (n,): the curve's knots, time
    rising, position never decreasing (``path_positions``, with standing-still fixes repeated at the
    position before them).
    """
    keep = np.isfinite(position_m) & np.isfinite(time_s)
    x, t = position_m[keep], time_s[keep]
    if x.shape[0] < 2 or segments.shape[0] < 3:
        return Traversals.concatenate([])
    order = np.argsort(t, kind="stable")
    x, t = np.maximum.accumulate(x[order]), t[order]
    starts = np.concatenate([[0.0], np.cumsum(length_m[segments])])
    inner = np.flatnonzero((starts[:-1] >= x[0]) & (starts[1:] <= x[-1]))
    if inner.shape[0] == 0:
        return Traversals.concatenate([])

    def first_reached(at: NDArray[np.float64]) -> NDArray[np.float64]:
        k = np.clip(np.searchsorted(x, at, side="left"), 1, x.shape[0] - 1)
        span = x[k] - x[k - 1]
        share = np.where(span > 0, (at - x[k - 1]) / np.where(span > 0, span, 1.0), 1.0)
        return t[k - 1] + np.clip(share, 0.0, 1.0) * (t[k] - t[k - 1])

    enter, leave = first_reached(starts[inner]), first_reached(starts[inner + 1])
    # Standing: each slow stretch's time goes to the segment where it stands (its midpoint).
    dt, dx = np.diff(t), np.diff(x)
    slow = (dt > 0) & (dx < standing_mps * dt)
    standing = np.zeros(inner.shape[0])
    if slow.any():
        where = np.searchsorted(starts, (x[:-1][slow] + x[1:][slow]) / 2.0, side="right") - 1
        slot = np.searchsorted(inner, where)
        hit = (slot < inner.shape[0]) & (inner[np.minimum(slot, inner.shape[0] - 1)] == where)
        np.add.at(standing, slot[hit], (dt[slow] - dx[slow] / CREEP_MPS)[hit].clip(0.0))
    duration = leave - enter
    standing = np.minimum(standing, duration)
    return Traversals(
        segment=segments[inner].astype(np.int64),
        entered_at=enter,
        duration_s=duration,
        standing_s=standing,
        trip=np.full(inner.shape[0], trip, dtype=np.int64),
    )


def plausible(traversals: Traversals, length_m: NDArray[np.float64]) -> NDArray[np.bool_]:
    """(k,) the traversals that describe driving: positive time, moving no faster than ``MAX_SPEED_MPS``
    and standing no longer than ``MAX_STANDING_S``."""
    moving = traversals.duration_s - traversals.standing_s
    return (
        (traversals.duration_s > 0)
        & (length_m[traversals.segment] <= MAX_SPEED_MPS * np.maximum(moving, 1e-9))
        & (traversals.standing_s <= MAX_STANDING_S)
    )


def trace_traversals(
    network_length_m: NDArray[np.float64],
    xy: NDArray[np.float64],
    time_s: NDArray[np.float64],
    pieces: list[tuple[NDArray[np.int64], NDArray[np.int64]]],
    point_segment: NDArray[np.int64],
    point_offset: NDArray[np.float64],
    *,
    trip: int = 0,
) -> Traversals:
    """Traversals of every piece of one matched trace.

    ``xy`` (n, 2): the fixes in local metres; ``time_s`` (n,); ``pieces``: each piece's (segment path,
    indices of its kept fixes, ascending); ``point_segment``/``point_offset`` (n,): the match of each fix
    (−1 where skipped). A skipped fix within ``STILL_M`` of the kept fix before it is the car standing there.
    """
    parts = []
    for segments, kept in pieces:
        if kept.shape[0] < 2 or segments.shape[0] < 3:
            continue
        position = path_positions(network_length_m, segments, point_segment[kept], point_offset[kept])
        knots_x, knots_t = [position], [time_s[kept]]
        gaps = np.flatnonzero(np.diff(kept) > 1)
        for g in gaps.tolist():
            between = np.arange(kept[g] + 1, kept[g + 1])
            still = between[np.linalg.norm(xy[between] - xy[kept[g]], axis=1) <= STILL_M]
            if still.shape[0]:
                knots_x.append(np.full(still.shape[0], position[g]))
                knots_t.append(time_s[still])
        parts.append(
            piece_traversals(network_length_m, segments, np.concatenate(knots_x), np.concatenate(knots_t), trip=trip)
        )
    return Traversals.concatenate(parts)
