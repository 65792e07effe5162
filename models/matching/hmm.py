"""HMM map matching after Newson & Krumm (2009): GPS points → a connected path of road segments.

States are candidate positions on segments near each point (within ``radius_m``, the ``max_candidates``
closest, from a k-d tree over the segments' polyline pieces). Emission: Gaussian in the distance from the
point to the candidate (σ = ``sigma_m``). Transition: exponential in |route distance − great-circle
distance| between consecutive points (β = ``beta_m``), with route distances from bounded shortest-path
searches on the turn graph (compiled). Viterbi picks the most likely sequence.

What real traces do is handled: points closer than 2σ to the last kept point are dropped (standing still,
as Newson & Krumm do); a stop — timed fixes that stay near their mean for a while, however the parked phone's
fix drifts and jumps — is one place on the route, its fixes standing still until the trace leaves it
(``MapMatcher._in_stop``); points with no candidate (off the map, outliers beyond the radius) are skipped; a
point no previous state can reach is first tried as an outlier (the next point must then connect to the
state before it), and points out of reach are held until a later point rejoins the piece — the trace breaks
only where they go on far away, or leave the map far away; U-turns inside a segment go round through the
turn graph. ``OnlineMatcher`` runs the same recursion one point at a time (bounded work per
point) and agrees with the batch result when the trip ends.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from models.matching.candidates import SegmentGeometryIndex
from models.matching.trace import Trace
from models.matching.viterbi import Candidates, Roads, extend_layer, glue_path, workspace
from models.network.roads import RoadNetwork

# Defaults chosen on the Porto taxi trips (15 s sampling, urban canyons; docs/evaluation.md).
SIGMA_M = 10.0
BETA_M = 50.0
RADIUS_M = 50.0
MAX_CANDIDATES = 8


@dataclass(frozen=True)
class MatcherConfig:
    sigma_m: float = SIGMA_M
    beta_m: float = BETA_M
    radius_m: float = RADIUS_M
    max_candidates: int = MAX_CANDIDATES
    #: route distances beyond ``route_factor`` × great-circle + ``route_slack_m`` are not considered
    route_factor: float = 2.5
    route_slack_m: float = 400.0
    #: no route is faster than this between two timed points (m/s): a longer jump is a gap in the trace
    max_speed_mps: float = 50.0
    #: log-probability of explaining a point as an outlier instead of by a road (see ``MapMatcher.step``)
    outlier_log_penalty: float = -13.0
    #: a point up to this far *behind* the previous one on the same segment is the same place (a stopped
    #: car's GPS drifting back), reached by a route of 0 m, not by a loop round the block
    backtrack_m: float = 50.0
    #: a trace that runs off the map for at least ``off_map_break_points`` points in a row and reaches farther
    #: than ``off_map_break_m`` from the last point matched breaks there, instead of being glued by whatever
    #: route joins its ends on the roads the extract has; a run that stays nearer (a car park, a lane the map
    #: lacks, the fix wandering off the road) rejoins the piece where the trace comes back
    off_map_break_m: float = 400.0
    off_map_break_points: int = 3
    #: up to this many points in a row that no state can reach are outliers whatever follows: a GPS glitch
    #: that jumps kilometres away and back. Beyond it, points out of reach are held while a later point may
    #: still rejoin the piece; the trace breaks when they go on together farther than ``off_map_break_m``
    #: from the last point matched (a gap in the data), or when more than ``max_held_points`` are held.
    max_outlier_run: int = 3
    max_held_points: int = 120
    #: held points that no later point rejoins from the last one matched may rejoin from up to this many
    #: matched points back, those becoming outliers (fixes in a car park beside another road, snapped to it)
    rewind_layers: int = 8
    #: a stop: timed fixes that stay within ``stop_radius_m`` of their mean for ``stop_after_s`` are one place
    #: (the stop's first matched point), and its fixes stand still until the trace leaves — fixes outside the
    #: radius for ``stop_leave_s``, or one farther than three radii. Multipath jumps shorter than that, and
    #: a car park off the map within the radius, stay part of the stop.
    stop_radius_m: float = 60.0
    stop_after_s: float = 30.0
    stop_leave_s: float = 10.0
    #: once a piece holds this many points, the start that every way back agrees on is decoded and its
    #: Viterbi layers are dropped (exact: see ``MapMatcher._settle``), so memory stays bounded on any length
    settle_after: int = 256


@dataclass
class MatchedPiece:
    """A connected stretch of the trace: its segment path and the trace points it explains."""

    segments: NDArray[np.int64]
    point_indices: NDArray[np.int64]


#: why a trace breaks between two pieces: points off the map in between; a jump faster than any car
#: (``max_speed_mps``) between the timed points either side; or no route within the bound otherwise
BreakReason = Literal["off_map", "too_fast", "no_route"]


@dataclass(frozen=True)
class Break:
    """Where the trace breaks: after point ``after`` (the previous piece's last point) and before point
    ``before`` (the next piece's first), and why (``BreakReason``)."""

    after: int
    before: int
    reason: BreakReason


@dataclass
class MatchResult:
    """Per point (n,): matched segment (−1 when skipped), offset along it, matched [lon, lat], distance to
    the GPS point; the pieces (split where no transition was feasible); counts of what was skipped."""

    pieces: list[MatchedPiece]
    point_segment: NDArray[np.int64]
    point_offset: NDArray[np.float64]
    point_lonlat: NDArray[np.float64]
    point_distance: NDArray[np.float64]
    stationary: int = 0
    off_map: int = 0
    outliers: int = 0
    breaks: int = 0
    #: one per break, in order: the break before ``pieces[k + 1]`` is ``break_points[k]``
    break_points: list[Break] = field(default_factory=list)

    @property
    def matched_share(self) -> float:
        """Share of the trace's points that lie on the matched path (skipped standing-still points count)."""
        n = self.point_segment.shape[0]
        return 1.0 - (self.off_map + self.outliers) / n if n else 0.0

    @property
    def segments(self) -> NDArray[np.int64]:
        """The longest piece's segment path."""
        if not self.pieces:
            return np.zeros(0, dtype=np.int64)
        return max(self.pieces, key=lambda p: p.point_indices.shape[0]).segments


class _Layer:
    """Viterbi state for one kept point: candidates, their scores and back-pointers."""

    __slots__ = (
        "back",
        "back_skip",
        "distance",
        "index",
        "offsets",
        "point_xy",
        "projected",
        "score",
        "segments",
        "suspicious",
        "time",
    )

    def __init__(
        self, index: int, segments, offsets, distance, projected, score, time: float, point_xy: list[float]
    ) -> None:
        self.index = index
        self.segments = segments  # (c,) closest first
        self.offsets = offsets
        self.distance = distance
        self.projected = projected
        self.score = score
        # (c,) index into the previous layer's candidates, and whether the best way in skipped the previous
        # point; set by ``MapMatcher.step`` (a piece's first layer keeps these empty: nothing is before it)
        self.back = _NO_BACK
        self.back_skip = _NO_SKIP
        self.suspicious = False  # reached only by a poor transition or fit: the next point may skip it
        self.time = time
        self.point_xy = point_xy  # [x, y] local metres (Python floats: distances between points are scalar work)

    def candidates(self) -> Candidates:
        """The layer's candidates and their current scores, as the compiled Viterbi step takes them."""
        return Candidates(self.segments, self.offsets, self.projected, self.score)


_NO_BACK = np.zeros(0, dtype=np.int64)
_NO_SKIP = np.zeros(0, dtype=bool)
_NO_LAYER = _Layer(-1, np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0), np.zeros((0, 2)), np.zeros(0), np.nan, [])


class MapMatcher:
    """Batch HMM map matching on one network (reuse it: the geometry index and workspaces are built once)."""

    def __init__(self, network: RoadNetwork, config: MatcherConfig | None = None) -> None:
        self.network = network
        self.config = config or MatcherConfig()
        self.index = SegmentGeometryIndex(network)
        end_xy = np.ascontiguousarray(self.index.to_xy(network.node_lonlat[network.segment_end_node]))
        self._roads = Roads(network.turn_offsets, network.turn_targets, network.length_m, end_xy)
        self._work = workspace(network.n_segments, network.n_turns)

    # -- the HMM pieces -------------------------------------------------------------------------------------
    def _bound(self, previous: _Layer, current: _Layer, great_circle: float) -> float:
        """Longest route (m) considered between two layers: a factor of the great-circle distance, and for
        timed points what a top speed covers."""
        cfg = self.config
        bound = cfg.route_factor * great_circle + cfg.route_slack_m
        elapsed = current.time - previous.time
        if elapsed == elapsed:  # not NaN
            bound = min(bound, cfg.max_speed_mps * max(elapsed, 1.0) + 2.0 * cfg.radius_m)
        return bound

    def _layer(self, index: int, xy: list[float], time: float = np.nan) -> _Layer | None:
        cfg = self.config
        segments, offsets, distance, projected, emission = self.index._search(
            xy, cfg.radius_m, cfg.max_candidates, cfg.sigma_m
        )
        if segments.shape[0] == 0:
            return None
        layer = _Layer(index, segments, offsets, distance, projected, emission, time, xy)
        return layer

    def step(
        self,
        previous: _Layer | None,
        current: _Layer,
        great_circle: float,
        before: _Layer | None = None,
        great_circle_before: float = 0.0,
        force_skip: bool = False,
    ) -> bool:
        """Extend the Viterbi recursion by one layer; False when no transition is feasible.

        Besides coming from the previous point's candidates, a candidate may come from the point before
        (``before``), explaining the previous point as an outlier at ``outlier_log_penalty`` — considered
        when the previous point was suspicious (a poor fit or a poor way in). The penalty stands for the
        previous point's emission and one transition, so both ways in cost the same number of terms.
        """
        if previous is None:
            return True
        use_before = before is not None and (previous.suspicious or force_skip)
        skipped = before if use_before and before is not None else _NO_LAYER
        score, back, back_skip, incoming, feasible = extend_layer(
            self._roads,
            self._work,
            previous.candidates(),
            skipped.candidates(),
            current.candidates(),
            great_circle,
            self._bound(previous, current, great_circle),
            great_circle_before,
            self._bound(skipped, current, great_circle_before) if use_before else 0.0,
            self.config.beta_m,
            self.config.backtrack_m,
            self.config.outlier_log_penalty,
        )
        if not feasible:
            return False
        current.suspicious = bool(
            incoming < -math.log(self.config.beta_m) - 3.0 or current.distance[0] > 2.0 * self.config.sigma_m
        )  # candidates come closest first
        current.score = score
        current.back = back
        current.back_skip = back_skip
        return True

    # -- batch ----------------------------------------------------------------------------------------------
    def match(self, trace: Trace) -> MatchResult:
        """Match a whole trace."""
        layers: list[list[_Layer]] = []  # one list per piece
        xy = self.index.to_xy(trace.points[:, :2]).tolist()
        times = trace.points[:, 2].tolist()
        state = _RunState()
        for i in range(trace.n_points):
            self._feed(i, xy[i], times[i], state, layers)
        self._end(state, layers)
        return self._finish(trace.n_points, layers, state)

    def _end(self, state: _RunState, layers: list[list[_Layer]]) -> None:
        """The trace ends: fixes held in a stop stood still; points out of reach that went on far away are a
        piece of their own, nearer ones outliers."""
        state.stationary += len(state.held)
        state.held = []
        last = state.last
        if len(state.pending) >= 2 and last is not None and self._far(state.pending[-1], last):
            self._flush_pending(state, layers)

    def _far(self, layer: _Layer, last: _Layer) -> bool:
        """Whether a point out of reach is too far from the last point matched to be a detour from it."""
        return _distance_xy(layer.point_xy, last.point_xy) > self.config.off_map_break_m

    def _feed(self, i: int, point_xy: list[float], time: float, state: _RunState, layers: list[list[_Layer]]) -> None:
        """Process point i (batch and online matching share this): bounded work — at most
        2 × max_candidates bounded searches, and a stop's held fixes once when the trace leaves it."""
        if time == time and state.last is not None and self._in_stop(i, point_xy, time, state, layers):
            return
        cfg = self.config
        last = state.last
        if last is not None and _distance_xy(point_xy, last.point_xy) < 2.0 * cfg.sigma_m:
            state.stationary += 1
            return
        layer = self._layer(i, point_xy, time)
        if layer is None:
            state.off_map += 1
            state.off_map_points.append(i)
            state.off_map_run_points += 1
            if last is not None:
                state.off_map_reach_m = max(state.off_map_reach_m, _distance_xy(point_xy, last.point_xy))
            return
        off_map_far = (
            state.off_map_run_points >= cfg.off_map_break_points and state.off_map_reach_m > cfg.off_map_break_m
        )
        state.off_map_reach_m, state.off_map_run_points = 0.0, 0
        if last is None:
            layers.append([layer])
            state.last = layer
            return
        if off_map_far:
            # Back on the map after going far off it: a new piece, not a guessed route between the two.
            state.pending.clear()  # stay counted as outliers
            self._break(state, last, layer)
            layers.append([layer])
            state.last = layer
            return
        pending = state.pending
        if len(pending) >= 2 and self._far(pending[-1], last) and self._continues(pending[-1], layer):
            # The points out of reach go on together far away: a relocation (a gap in the data), not a detour
            # to come back from (however long ago the last point matched, and so however far a car could go).
            pending.append(layer)
            state.outliers += 1
            if len(pending) > cfg.max_outlier_run:
                self._flush_pending(state, layers)
            return
        piece = layers[-1]
        before = piece[-2] if len(piece) >= 2 else None
        great_circle = _distance_xy(point_xy, last.point_xy)
        great_circle_before = _distance_xy(point_xy, before.point_xy) if before is not None else 0.0
        if self.step(last, layer, great_circle, before, great_circle_before) or (
            before is not None and self.step(last, layer, great_circle, before, great_circle_before, force_skip=True)
        ):
            self._extend(state, layers, layer)  # a burst of glitches the trace came back from: outliers
            return
        # Unreachable from the last points: an outlier unless the points after it go on far away from them.
        pending.append(layer)
        state.outliers += 1
        if len(pending) > cfg.max_outlier_run:
            if self._far(layer, last) or len(pending) > cfg.max_held_points:
                self._flush_pending(state, layers)
            else:
                self._rewind(state, layers, layer)

    def _extend(self, state: _RunState, layers: list[list[_Layer]], layer: _Layer) -> None:
        """``layer`` joins the current piece (its recursion step done): the points held out of reach before it
        stay outliers, and the piece's agreed start is settled once it is long."""
        piece = layers[-1]
        piece.append(layer)
        state.last = layer
        state.pending.clear()
        if len(piece) >= self.config.settle_after:
            self._settle(state, layers)

    def _rewind(self, state: _RunState, layers: list[list[_Layer]], layer: _Layer) -> None:
        """Points out of reach that stay near: rejoin ``layer`` (the latest of them) from up to
        ``rewind_layers`` matched points back, those points and the other held ones becoming outliers. The
        piece's last layers are dropped (exact, as for a stop) — never past a settled start (``_settle`` keeps
        that many)."""
        piece = layers[-1]
        for k in range(1, min(self.config.rewind_layers, len(piece) - 1) + 1):
            earlier = piece[-k - 1]
            if self.step(earlier, layer, _distance_xy(layer.point_xy, earlier.point_xy)):
                del piece[-k:]
                state.outliers += k - 1  # the k dropped become outliers; ``layer`` is not one any more
                self._extend(state, layers, layer)
                return

    def _continues(self, previous: _Layer, current: _Layer) -> bool:
        """Whether a car could drive from one point to the next in the time between (untimed: yes)."""
        elapsed = current.time - previous.time
        if elapsed != elapsed:
            return True
        return _distance_xy(current.point_xy, previous.point_xy) <= self.config.max_speed_mps * max(elapsed, 1.0)

    def _in_stop(self, i: int, xy: list[float], time: float, state: _RunState, layers: list[list[_Layer]]) -> bool:
        """Follow the stop the trace may be making; True when fix i stands still in one (or is held while the
        trace may be leaving it), False when it is to be matched as usual.

        A candidate stop is the mean of the fixes since it began. Fixes within ``stop_radius_m`` of it join
        it; once it has lasted ``stop_after_s`` (three fixes at least) it is a stop (``_begin_stop``), and the
        fixes within the radius after that stand still. The trace has left a candidate when it has been
        outside the radius for ``stop_leave_s`` or is three radii away (a new candidate starts there, or
        where it comes back); in a stop, the fixes outside are held until then, and stand still too if the
        trace comes back sooner (a multipath jump), or are matched as usual if it has left."""
        cfg = self.config
        stop = state.stop
        if stop is None:
            state.stop = _Stop(i, time, xy)
            return False
        distance = _distance_xy(xy, stop.centre)
        if distance <= cfg.stop_radius_m:
            if not stop.dwelling and time - stop.outside_since >= cfg.stop_leave_s:
                state.stop = _Stop(i, time, xy)  # the trace went away and came back: a new candidate
                return False
            stop.add(xy)
            stop.outside_since = math.nan
            if stop.dwelling:
                state.stationary += 1 + len(state.held)  # the held fixes came back: the phone's jumps
                state.held = []
                return True
            if stop.n >= 3 and time - stop.first_time >= cfg.stop_after_s:
                self._begin_stop(stop, state, layers)
                state.stationary += 1
                return True
            return False
        if stop.outside_since != stop.outside_since:
            stop.outside_since = time
        left = distance > 3.0 * cfg.stop_radius_m or time - stop.outside_since >= cfg.stop_leave_s
        if not stop.dwelling:
            if left:
                state.stop = _Stop(i, time, xy)
            return False
        if not left:
            state.held.append((i, xy, time))
            return True
        # The trace has left the stop: the held fixes and this one are matched as usual, in order.
        held, state.held, state.stop = [*state.held, (i, xy, time)], [], None
        for j, point_xy, t in held:
            self._feed(j, point_xy, t, state, layers)
        return True

    def _begin_stop(self, stop: _Stop, state: _RunState, layers: list[list[_Layer]]) -> None:
        """The candidate is a stop: of its points matched so far, the one nearest its mean stands for it, and
        what was kept of the stop after that one — matched points (the phone's drift and jumps), points held
        out of reach, points off the map — stood still (dropping the last layers of a piece is exact:
        Viterbi's forward pass never looked back at them)."""
        stop.dwelling = True
        first = stop.first_index
        if layers:
            piece = layers[-1]
            inside = [k for k, layer in enumerate(piece) if layer.index >= first]
            centre = stop.centre
            place = min(inside, key=lambda k: _distance_xy(piece[k].point_xy, centre)) if inside else len(piece) - 1
            state.stationary += len(piece) - place - 1
            del piece[place + 1 :]
            state.last = piece[place]
        held = sum(1 for layer in state.pending if layer.index >= first)
        state.outliers -= held
        state.stationary += held
        state.pending = [layer for layer in state.pending if layer.index < first]
        off = len(state.off_map_points) - bisect.bisect_left(state.off_map_points, first)
        if off:
            del state.off_map_points[-off:]
            state.off_map -= off
            state.stationary += off
            state.off_map_reach_m, state.off_map_run_points = 0.0, 0

    def _flush_pending(self, state: _RunState, layers: list[list[_Layer]]) -> None:
        """The held points out of reach were not a glitch (more of them in a row than ``max_outlier_run``, or
        the trace ends on them): a new piece starts at the first, and the rest join it where they can."""
        held, state.pending = state.pending, []
        state.outliers -= len(held)
        for layer in held:
            last = state.last
            assert last is not None
            if layer is not held[0] and self.step(last, layer, _distance_xy(layer.point_xy, last.point_xy)):
                layers[-1].append(layer)
            else:
                self._break(state, last, layer)
                layers.append([layer])
            state.last = layer

    def _break(self, state: _RunState, last: _Layer, first: _Layer) -> None:
        """Record a break between a piece's last layer and the next piece's first, with its reason."""
        state.breaks += 1
        reason: BreakReason
        at = bisect.bisect_right(state.off_map_points, last.index)
        if at < len(state.off_map_points) and state.off_map_points[at] < first.index:
            reason = "off_map"  # points off the map between the two
        elif (
            first.time == first.time
            and last.time == last.time
            and _distance_xy(first.point_xy, last.point_xy)
            > self.config.max_speed_mps * max(first.time - last.time, 1.0)
        ):
            reason = "too_fast"
        else:
            reason = "no_route"
        state.break_points.append(Break(last.index, first.index, reason))

    def _backtrack(self, piece: list[_Layer], choice: int) -> tuple[list[_Layer], list[int], int]:
        """The kept layers of a piece and their chosen candidates, first to last, from ``choice`` on its last
        layer back to its first (a skip jumps over the previous layer: an outlier); and how many it skipped."""
        kept: list[tuple[int, int]] = []  # (layer position, candidate), last first
        skipped = 0
        k = len(piece) - 1
        while k >= 0:
            kept.append((k, choice))
            layer = piece[k]
            if k == 0:
                break
            step_back = 2 if layer.back_skip[choice] else 1
            skipped += step_back - 1
            choice = int(layer.back[choice])
            k -= step_back
        kept.reverse()
        return [piece[k] for k, _ in kept], [c for _, c in kept], skipped

    def _assemble(self, piece: list[_Layer], chosen: list[int]) -> list[int]:
        """The connected segment path through the chosen candidates of kept layers (``glue_path``; the
        route bound gets 10 km of slack: these points are known to connect)."""
        cfg = self.config
        path = glue_path(
            self._roads,
            self._work,
            np.array([layer.segments[c] for layer, c in zip(piece, chosen, strict=True)], dtype=np.int64),
            np.array([layer.offsets[c] for layer, c in zip(piece, chosen, strict=True)], dtype=np.float64),
            np.array([layer.point_xy for layer in piece], dtype=np.float64).reshape(-1, 2),
            cfg.route_factor,
            cfg.route_slack_m + 1e4,
            cfg.backtrack_m,
        )
        return path.tolist()

    @staticmethod
    def _records(
        piece: list[_Layer], chosen: list[int]
    ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(point indices, segments, offsets, xy (n, 2), distances) of the chosen candidates."""
        index = np.array([layer.index for layer in piece], dtype=np.int64)
        segment = np.array([layer.segments[c] for layer, c in zip(piece, chosen, strict=True)], dtype=np.int64)
        offset = np.array([layer.offsets[c] for layer, c in zip(piece, chosen, strict=True)], dtype=np.float64)
        xy = np.array([layer.projected[c] for layer, c in zip(piece, chosen, strict=True)], dtype=np.float64)
        distance = np.array([layer.distance[c] for layer, c in zip(piece, chosen, strict=True)], dtype=np.float64)
        return index, segment, offset, xy.reshape(-1, 2), distance

    def _settle(self, state: _RunState, layers: list[list[_Layer]]) -> None:
        """Decode the start of the current piece that every way back agrees on and drop its layers.

        Follow the back-pointers of every live candidate of the last two layers (a later point may skip the
        last one), latest first, until they all stand on one candidate of one layer p (none jumping over it).
        Every later answer goes back through one of those candidates, so p's candidate and everything before
        it are what the whole-trace decode chooses: they are decoded now, and the piece keeps its layers from
        p on (p's back-pointers are never followed again: it is the piece's first layer now). Exact; memory
        stays bounded by the layers since p."""
        piece = layers[-1]
        last = len(piece) - 1
        # The next point may come from the last layer or, skipping it as an outlier, from the one before.
        chains = {(k, j) for k in (last, last - 1) for j in np.nonzero(np.isfinite(piece[k].score))[0].tolist()}
        while len(chains) > 1:
            position = max(k for k, _ in chains)
            if position == 0:
                return  # no agreement inside the piece yet
            moved = set()
            for k, c in chains:
                if k == position:
                    layer = piece[k]
                    moved.add((k - (2 if layer.back_skip[c] else 1), int(layer.back[c])))
                else:
                    moved.add((k, c))
            chains = moved
        if not chains:
            return
        ((p, c),) = chains
        # Keep ``rewind_layers`` layers after the settled start (``_rewind`` may drop them): walk back the chain.
        while p > last - self.config.rewind_layers and p > 0:
            layer = piece[p]
            p, c = p - (2 if layer.back_skip[c] else 1), int(layer.back[c])
        if p <= 0:
            return
        stop = state.stop
        if stop is not None and not stop.dwelling and piece[p].index >= stop.first_index:
            return  # the candidate stop may still become one and drop the layers after its place: later
        kept, chosen, skipped = self._backtrack(piece[: p + 1], c)
        prefix = state.settled.setdefault(len(layers) - 1, _Prefix())
        segments = self._assemble(kept, chosen)
        if prefix.segments:
            segments = segments[1:]  # the first is the previous settling's last
        prefix.segments.extend(segments)
        records = self._records(kept, chosen)
        if prefix.parts:  # the first point is the previous settling's last: keep one
            records = tuple(part[1:] for part in records)  # type: ignore[assignment]
        prefix.parts.append(records)
        prefix.outliers += skipped
        del piece[:p]

    def _decode_piece(
        self, piece: list[_Layer], prefix: _Prefix | None
    ) -> tuple[list[_Layer], list[int], int, list[int]]:
        """A piece's best way back from its most likely last candidate: the layers kept, the candidate chosen in
        each, the outliers skipped, and the segment path (after the settled ``prefix``'s, when there is one)."""
        kept, chosen, skipped = self._backtrack(piece, int(np.argmax(piece[-1].score)))
        segments = self._assemble(kept, chosen)
        if prefix is not None:
            segments = prefix.segments + segments[1:]  # the piece's first layer is the prefix's last
        return kept, chosen, skipped, segments

    def _finish(self, n: int, layers: list[list[_Layer]], state: _RunState) -> MatchResult:
        point_segment = np.full(n, -1, dtype=np.int64)
        point_offset = np.full(n, np.nan)
        point_xy = np.full((n, 2), np.nan)
        point_distance = np.full(n, np.nan)
        pieces = []
        outliers = state.outliers
        for position, piece in enumerate(layers):
            prefix = state.settled.get(position)
            kept, chosen, skipped, segments = self._decode_piece(piece, prefix)
            outliers += skipped
            parts = [self._records(kept, chosen)]
            if prefix is not None:
                parts = [*prefix.parts, tuple(part[1:] for part in parts[0])]  # type: ignore[list-item]
                outliers += prefix.outliers
            for index, segment, offset, xy, distance in parts:
                point_segment[index] = segment
                point_offset[index] = offset
                point_xy[index] = xy
                point_distance[index] = distance
            indices = np.concatenate([part[0] for part in parts])
            pieces.append(MatchedPiece(np.array(segments, dtype=np.int64), indices))
        lonlat = self.index.to_lonlat(point_xy)
        return MatchResult(
            pieces=pieces,
            point_segment=point_segment,
            point_offset=point_offset,
            point_lonlat=lonlat,
            point_distance=point_distance,
            stationary=state.stationary,
            off_map=state.off_map,
            outliers=outliers,
            breaks=state.breaks,
            break_points=list(state.break_points),
        )


def _distance_xy(a: list[float], b: list[float]) -> float:
    """Metres between two local points [x, y]."""
    return math.hypot(a[0] - b[0], a[1] - b[1])


@dataclass
class _Prefix:
    """The settled start of a piece (``MapMatcher._settle``): its segment path, ending on the segment of the
    layer the piece now starts with, and its points' matches, that layer's included."""

    segments: list[int] = field(default_factory=list)
    parts: list[
        tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]
    ] = field(default_factory=list)  # (point indices, segments, offsets, xy (n, 2), distances) per settling
    outliers: int = 0


@dataclass
class _RunState:
    last: _Layer | None = None
    pending: list[_Layer] = field(default_factory=list)  # points no state could reach, held until a later one decides
    stationary: int = 0
    off_map: int = 0
    outliers: int = 0
    breaks: int = 0
    break_points: list[Break] = field(default_factory=list)
    off_map_points: list[int] = field(default_factory=list)  # indices, ascending
    off_map_reach_m: float = 0.0  # farthest the points off the map since one on it are from the last matched
    off_map_run_points: int = 0  # how many points that run has
    settled: dict[int, _Prefix] = field(default_factory=dict)  # by piece position in the layers
    stop: _Stop | None = None  # the stop the trace may be making (``MapMatcher._in_stop``)
    held: list[tuple[int, list[float], float]] = field(default_factory=list)  # (index, xy, time) outside a stop


class _Stop:
    """A candidate stop: the mean of its fixes, when and where it began, since when the trace is outside it."""

    __slots__ = ("centre", "dwelling", "first_index", "first_time", "n", "outside_since")

    def __init__(self, index: int, time: float, xy: list[float]) -> None:
        self.first_index, self.first_time = index, time
        self.centre, self.n = list(xy), 1
        self.outside_since = math.nan
        self.dwelling = False

    def add(self, xy: list[float]) -> None:
        self.n += 1
        self.centre[0] += (xy[0] - self.centre[0]) / self.n
        self.centre[1] += (xy[1] - self.centre[1]) / self.n


class OnlineMatcher:
    """Map matching one point at a time for a live trip: bounded work per point (the batch recursion's
    step), the current segment after each point, and — when the trip ends — exactly the batch result."""

    def __init__(self, matcher: MapMatcher) -> None:
        self.matcher = matcher
        self._layers: list[list[_Layer]] = []
        self._state = _RunState()
        self._count = 0

    def push(self, lon: float, lat: float, time: float = np.nan) -> int | None:
        """Add a point; returns the most likely current segment (None until a point is on the map)."""
        point_xy = self.matcher.index.to_xy(np.array([lon, lat], dtype=np.float64)).tolist()
        self.matcher._feed(self._count, point_xy, float(time), self._state, self._layers)
        self._count += 1
        return self.current_segment

    @property
    def current_segment(self) -> int | None:
        last = self._state.last
        if last is None:
            return None
        return int(last.segments[int(np.argmax(last.score))])

    @property
    def break_points(self) -> list[Break]:
        """Where the trip broke into pieces so far, and why."""
        return list(self._state.break_points)

    def path_so_far(self) -> NDArray[np.int64]:
        """The most likely segment path of the current piece, given the points so far."""
        if not self._layers:
            return np.zeros(0, dtype=np.int64)
        # The piece's path as ``_finish`` assembles it, without the per-point records of the whole trip (an
        # update asks for the path alone: O(points since the last settling), not O(points)).
        prefix = self._state.settled.get(len(self._layers) - 1)
        return np.array(self.matcher._decode_piece(self._layers[-1], prefix)[3], dtype=np.int64)

    def finish(self) -> MatchResult:
        """The match of the whole trip (identical to ``MapMatcher.match`` on the same points)."""
        state = _RunState(
            stationary=self._state.stationary,
            off_map=self._state.off_map,
            outliers=self._state.outliers,
            breaks=self._state.breaks,
            break_points=list(self._state.break_points),
            settled=self._state.settled,
            last=self._state.last,
            pending=list(self._state.pending),
            held=list(self._state.held),
        )
        layers = [list(piece) for piece in self._layers]
        self.matcher._end(state, layers)  # as MapMatcher.match does at the end of a trace
        return self.matcher._finish(self._count, layers, state)
