"""Where is the driver going? Destination priors and the posterior from a partial trip (seed Eq. 15).

Prior (Predestination style, Krumm & Horvitz 2006): a mixture of the user's past trip ends and the
population's, each smoothed by a Gaussian kernel over segment positions, plus an open-world share spread
over all road length (people also go to places never seen before). The user's share grows with their
number of trips: n / (n + ``USER_TRUST_TRIPS``).

Posterior: P(g | o→…→x) ∝ P(g) Z(x→g) / Z(o→g). ``DestinationTracker`` computes Z(o→·) once per trip and
one Z(x→·) per new current segment x. ``places`` merges nearby segments into places with probabilities;
``point_estimate`` is the single best guess under distance loss (the posterior's geometric median), which
hedges between the places where the most probable one is a gamble.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from models import kernels
from models.maxent.inference import destination_log_posterior
from models.maxent.partition import HUGE, TINY, PartitionSolver
from models.network.geo import LocalProjection
from models.network.roads import RoadNetwork

USER_TRUST_TRIPS = 5.0
OPEN_WORLD = 0.05
KERNEL_M = 250.0
#: the kernel bandwidths (m) ``choose_bandwidth`` picks from
BANDWIDTH_CANDIDATES: tuple[float, ...] = (250.0, 500.0, 1000.0)


class SegmentIndex:
    """Segment midpoints in local metres (equirectangular about the network's centre) with a k-d tree."""

    def __init__(self, network: RoadNetwork) -> None:
        offsets = network.geometry_offsets
        points = network.geometry_lonlat
        # Midpoint by vertex count is enough for a kernel; the exact middle of long bends does not matter.
        middle = (offsets[:-1] + offsets[1:] - 1) // 2
        lonlat = (points[middle] + points[np.minimum(middle + 1, offsets[1:] - 1)]) / 2.0
        self.lonlat = lonlat
        self.centre = lonlat.mean(axis=0)
        projection = LocalProjection(float(self.centre[0]), float(self.centre[1]))
        self.to_xy, self.to_lonlat = projection.to_xy, projection.to_lonlat
        self.xy = self.to_xy(lonlat)
        self.tree = cKDTree(self.xy)
        #: (m,) every midpoint's 100 m cell (``point_estimate``'s pooling, asked on every live update)
        self.cells = cell_keys(self.xy, 100.0)
        self._grids: dict[float, PointGrid] = {}

    def grid(self, cell_m: float) -> PointGrid:
        """The midpoints bucketed into square cells of side ``cell_m`` (built once per side)."""
        found = self._grids.get(cell_m)
        if found is None:
            found = self._grids[cell_m] = PointGrid.build(self.xy, cell_m)
        return found


@dataclass(frozen=True)
class PointGrid:
    """(m, 2) points bucketed into square cells: cell c = i·ny + j of ``shape`` (nx, ny) from ``origin`` holds
    the points ``items[start[c]:start[c + 1]]``."""

    origin: NDArray[np.float64]  # (2,)
    shape: NDArray[np.int64]  # (2,) nx, ny
    start: NDArray[np.int64]  # (nx·ny + 1,)
    items: NDArray[np.int64]  # (m,)

    @classmethod
    def build(cls, xy: NDArray[np.float64], cell_m: float) -> PointGrid:
        origin = xy.min(axis=0) if xy.shape[0] else np.zeros(2)
        cell = np.floor((xy - origin) / cell_m).astype(np.int64)
        shape = cell.max(axis=0) + 1 if xy.shape[0] else np.ones(2, dtype=np.int64)
        key = cell[:, 0] * shape[1] + cell[:, 1]
        items = np.argsort(key, kind="stable").astype(np.int64)
        start = np.searchsorted(key[items], np.arange(int(shape[0] * shape[1]) + 1)).astype(np.int64)
        return cls(np.ascontiguousarray(origin, dtype=np.float64), shape.astype(np.int64), start, items)


#: trip-end segments whose neighbourhoods ``kernel_density`` asks the k-d tree for at once
_DENSITY_CHUNK = 256


def kernel_mass(index: SegmentIndex, ends: NDArray[np.int64], bandwidth_m: float = KERNEL_M) -> NDArray:
    """(m,) the unnormalised Gaussian kernel sum of ``bandwidth_m`` over segment midpoints (cut at 3 bandwidths)
    of (n,) past trip-end segments: additive, so the mass of more ends is this plus theirs."""
    m = index.xy.shape[0]
    mass = np.zeros(m)
    # Each distinct end once, weighted by how often trips ended there, and its neighbourhood asked for a chunk
    # of ends at a time: a wide kernel's neighbourhoods hold much of the map, and all of them at once would not
    # fit in memory.
    distinct, counts = np.unique(ends, return_counts=True)
    for start in range(0, distinct.shape[0], _DENSITY_CHUNK):
        chunk = slice(start, start + _DENSITY_CHUNK)
        pairs = cKDTree(index.xy[distinct[chunk]]).sparse_distance_matrix(
            index.tree, 3.0 * bandwidth_m, output_type="coo_matrix"
        )
        weight = counts[chunk][pairs.row] * np.exp(-0.5 * (pairs.data / bandwidth_m) ** 2)
        mass += np.bincount(pairs.col, weights=weight, minlength=m)
    return mass


def normalised_mass(mass: NDArray[np.float64]) -> NDArray[np.float64]:
    """(m,) a ``kernel_mass`` as probabilities; uniform when it holds no end."""
    total = mass.sum()
    return mass / total if total > 0 else np.full(mass.shape[0], 1.0 / mass.shape[0])


def kernel_density(index: SegmentIndex, ends: NDArray[np.int64], bandwidth_m: float = KERNEL_M) -> NDArray:
    """(m,) probabilities: past trip-end segments smoothed by a Gaussian kernel of ``bandwidth_m`` over
    segment midpoints (cut at 3 bandwidths), normalised. Uniform when there are no ends."""
    return normalised_mass(kernel_mass(index, ends, bandwidth_m))


def destination_prior(
    network: RoadNetwork,
    index: SegmentIndex,
    user_ends: NDArray[np.int64],
    population_ends: NDArray[np.int64],
    *,
    bandwidth_m: float = KERNEL_M,
    open_world: float = OPEN_WORLD,
    population_density: NDArray[np.float64] | None = None,
    user_trust_trips: float = USER_TRUST_TRIPS,
) -> NDArray[np.float64]:
    """(m,) P(g): (1 − open_world)·[w·K(user ends) + (1 − w)·K(population ends)] + open_world·length share,
    with w = n_user / (n_user + ``user_trust_trips``) (∞: everyone's ends alone). ``population_density``:
    K(population ends), when the caller keeps it (it is the same for every user)."""
    if not 0.0 <= open_world <= 1.0:
        raise ValueError("open_world must lie in [0, 1]")
    if not user_trust_trips > 0.0:
        raise ValueError("user_trust_trips must be positive")
    n_user = float(user_ends.shape[0])
    trust = n_user / (n_user + user_trust_trips) if math.isfinite(user_trust_trips) else 0.0
    seen = trust * kernel_density(index, user_ends, bandwidth_m) if trust > 0.0 else np.zeros(index.xy.shape[0])
    if population_density is None:
        population_density = kernel_density(index, population_ends, bandwidth_m)
    seen += (1.0 - trust) * population_density
    anywhere = network.length_m / network.length_m.sum()
    return (1.0 - open_world) * seen + open_world * anywhere


class DestinationTracker:
    """The destination posterior of one trip in progress: Z(o→·) once, Z(x→·) per new current segment.

    The partition functions are kept in the linear domain while they stay in the solver's safe range (they
    almost always do): the posterior is then a ratio, P(g) Z(x→g) / Z(o→g), with no logarithm or exponential
    per goal; the log domain takes over where they do not (``update`` always answers in it)."""

    def __init__(self, solver: PartitionSolver, prior: NDArray[np.float64], origin: int) -> None:
        if prior.shape != (solver.n_segments,) or np.any(prior < 0) or not np.isclose(prior.sum(), 1.0):
            raise ValueError("prior must be a probability vector over segments")
        self.solver = solver
        self.prior = np.ascontiguousarray(prior, dtype=np.float64)
        self.origin = origin
        self.z_from_origin = solver.z_from(origin)  # None: outside the linear range
        self._log_z_from_origin = None if self.z_from_origin is not None else solver.log_z_from(origin)
        self._log_prior: NDArray[np.float64] | None = None
        self.current = origin
        # Computed when first asked (a live trip asks for probabilities, never for this log form).
        self._log_posterior: NDArray[np.float64] | None = None
        self._probability: NDArray[np.float64] | None = None
        # log Σ_g w_g Z(·→g) with w_g = P(g) / Z(o→g), once the next turn is asked for
        self._log_toward: NDArray[np.float64] | None = None

    @property
    def nbytes(self) -> int:
        """Bytes of the (m,) vectors it holds now."""
        held = (self.prior, self.z_from_origin, self._log_z_from_origin, self._log_prior, self._log_posterior,
                self._probability, self._log_toward)  # fmt: skip
        return int(sum(a.nbytes for a in held if a is not None))

    @property
    def log_prior(self) -> NDArray[np.float64]:
        if self._log_prior is None:
            with np.errstate(divide="ignore"):
                self._log_prior = np.log(self.prior)
        return self._log_prior

    @property
    def log_z_from_origin(self) -> NDArray[np.float64]:
        """(m,) log Z(o→·)."""
        if self._log_z_from_origin is None:
            assert self.z_from_origin is not None
            self._log_z_from_origin = np.log(self.z_from_origin)
        return self._log_z_from_origin

    def _log_z_origin_at(self, segment: int) -> float:
        """log Z(o→segment), from whichever form the tracker holds."""
        if self._log_z_from_origin is not None:
            return float(self._log_z_from_origin[segment])
        assert self.z_from_origin is not None
        return float(np.log(self.z_from_origin[segment])) if self.z_from_origin[segment] > 0 else -np.inf

    def _log_z_from(self, current: int) -> NDArray[np.float64]:
        return self.log_z_from_origin if current == self.origin else self.solver.log_z_from(current)

    def update(self, current: int) -> NDArray[np.float64]:
        """(m,) log P(g | trip so far) after reaching segment ``current`` (cached while it stays the same)."""
        if current != self.current or self._log_posterior is None:
            log_z_from_current = self._log_z_from(current)
            self.current, self._probability = current, None
            self._log_posterior = destination_log_posterior(self.log_prior, self.log_z_from_origin, log_z_from_current)
        return self._log_posterior

    def prepare_turns(self) -> None:
        """Solve for Σ_g w_g Z(·→g) (``next_turns``) now: one vector more for the trip (the weights w are not
        kept), e.g. before the trip is weighed for a cache."""
        if self._log_toward is not None:
            return
        z_origin = self.z_from_origin
        if z_origin is not None:  # linear, scaled to its largest weight, while the solution stays in range
            with np.errstate(divide="ignore", invalid="ignore"):
                weight = np.where(self.prior > 0, self.prior / z_origin, 0.0)
            top = float(weight.max())
            if np.isfinite(top) and top > 0:
                toward = self.solver.solve(weight / top)
                if toward.min() >= TINY and toward.max() <= HUGE:
                    self._log_toward = np.log(toward) + np.log(top)
                    return
        with np.errstate(divide="ignore"):
            if self._log_z_from_origin is not None:
                log_z = self._log_z_from_origin
            else:
                assert z_origin is not None
                log_z = np.log(z_origin)
            self._log_toward = self.solver.log_solve(np.log(self.prior) - log_z)

    def next_turns(
        self, current: int, targets: NDArray[np.int64], turn_rewards: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], float]:
        """(j,) P(the next segment is each of ``targets``, the j segments the turns out of ``current`` lead
        to | the trip so far), marginal over the destination posterior (seed Eq. 8 weighted by Eq. 15), and
        P(the trip ends on ``current``); together they sum to 1. With w_g = P(g) / Z(o→g):

            P(s→t | trip) ∝ exp(r_{s→t}) Σ_g w_g Z(t→g),    P(end on s) ∝ w_s

        (Z(s→g) = δ_sg + Σ_t exp(r_{s→t}) Z(t→g) splits the posterior's normaliser so). Σ_g w_g Z(·→g) is
        one solve per trip, (I − A) v = w in the log domain, kept; ``turn_rewards`` (j,) are r_{s→t}."""
        self.prepare_turns()
        assert self._log_toward is not None
        with np.errstate(divide="ignore"):
            log_stop = float(np.log(self.prior[current]) - self._log_z_origin_at(current))
        logits = np.append(np.asarray(turn_rewards, dtype=np.float64) + self._log_toward[targets], log_stop)
        top = float(logits.max())
        if not np.isfinite(top):
            return np.zeros(len(targets)), 1.0
        p = np.exp(logits - top)
        p /= p.sum()
        return p[:-1], float(p[-1])

    def probability(self, current: int) -> NDArray[np.float64]:
        """(m,) P(g | trip so far) after reaching segment ``current`` — ``exp(update(current))`` — in one
        compiled pass (``kernels.posterior_ratio`` on linear Z, else ``kernels.posterior_probability``: what
        serving asks for on every live update). Cached while ``current`` stays; the tracker keeps one of the
        two forms, not both."""
        if current == self.current and self._probability is not None:
            return self._probability
        if current == self.current and self._log_posterior is not None:
            self._probability = np.exp(self._log_posterior)
        else:
            out = np.empty(self.prior.shape[0])
            z_origin = self.z_from_origin
            z_current = None
            if z_origin is not None:
                z_current = z_origin if current == self.origin else self.solver.z_from(current)
            if (
                z_origin is None
                or z_current is None
                or not kernels.posterior_ratio(self.prior, z_origin, z_current, out)
            ):
                kernels.posterior_probability(self.log_prior, self.log_z_from_origin, self._log_z_from(current), out)
            self.current, self._probability = current, out
        self._log_posterior = None
        return self._probability


@dataclass(frozen=True)
class Place:
    """Nearby destination segments merged: where, how likely, and its most likely segment."""

    lon: float
    lat: float
    probability: float
    segment: int
    segments: NDArray[np.int64]


def places(index: SegmentIndex, probability: NDArray[np.float64], k: int, *, radius_m: float = KERNEL_M) -> list[Place]:
    """The ``k`` most likely places: greedily, the most probable unclaimed segment claims every unclaimed
    segment within ``radius_m``; a place's probability is the sum over its segments, its location their
    probability-weighted mean. Compiled, over a grid of ``radius_m`` cells (``kernels.claim_places``: a scan
    for each place's head instead of sorting the segments, the 3 × 3 cells around it instead of a k-d tree
    query)."""
    if k < 1:
        raise ValueError("k must be at least 1")
    m = probability.shape[0]
    probability = np.ascontiguousarray(probability, dtype=np.float64)
    grid = index.grid(radius_m)
    place_of = np.full(m, -1, dtype=np.int64)
    tops, totals, locations = np.empty(k, dtype=np.int64), np.empty(k), np.empty((k, 2))
    found = kernels.claim_places(
        probability, index.xy, index.lonlat, radius_m, grid.origin, grid.shape, grid.start, grid.items,
        k, place_of, tops, totals, locations,
    )  # fmt: skip
    claimed = np.flatnonzero(place_of >= 0)
    members = claimed[np.argsort(place_of[claimed], kind="stable")]  # by place, each place's in increasing order
    bounds = np.searchsorted(place_of[members], np.arange(found + 1))
    out = [
        Place(
            float(locations[p, 0]),
            float(locations[p, 1]),
            float(totals[p]),
            int(tops[p]),
            members[bounds[p] : bounds[p + 1]].astype(np.int64),
        )
        for p in range(found)
    ]
    return sorted(out, key=lambda place: -place.probability)


def cell_keys(xy: NDArray[np.float64], cell_m: float) -> NDArray[np.int64]:
    """(m,) the index of each (m, 2) point's square cell of side ``cell_m`` (row-major over their bounding box)."""
    cell = np.floor((xy - xy.min(axis=0)) / cell_m).astype(np.int64)
    return np.asarray(cell[:, 0] * (int(cell[:, 1].max()) + 1) + cell[:, 1], dtype=np.int64)


def point_estimate(
    xy: NDArray[np.float64],
    probability: NDArray[np.float64],
    *,
    mass: float = 0.999,
    tol_m: float = 0.5,
    cell_m: float = 100.0,
    cells: NDArray[np.int64] | None = None,
) -> NDArray[np.float64]:
    """(2,) the point y minimising the expected distance Σ_s P(s) |xy_s − y| (the Bayes guess when an answer
    is scored by its distance to the true end): the geometric median of the (m,) distribution over the (m, 2)
    points ``xy``, by Weiszfeld's iteration from the mean, over the most probable points holding ``mass`` of
    the probability. With ``cell_m`` > 0 the probability is first pooled into square cells of that side, each
    at its probability-weighted centroid (a posterior spreads over tens of thousands of segments; a few
    thousand cells move the answer by metres, and the live-trip path pays milliseconds less); 0 keeps every
    point; ``cells`` (m,) the points' cells, ``cell_keys(xy, cell_m)`` computed once by a caller that asks many
    times about the same points. Distances are floored at 1 m so that the iteration never divides by zero."""
    total = float(probability.sum())
    if probability.shape != (xy.shape[0],) or not total > 0:
        raise ValueError("probability must be a non-negative (m,) vector with positive mass")
    points, weight = np.ascontiguousarray(xy, dtype=np.float64), np.ascontiguousarray(probability, dtype=np.float64)
    if cell_m > 0.0:
        key = cell_keys(xy, cell_m) if cells is None else np.ascontiguousarray(cells, dtype=np.int64)
        x, y = kernels.pooled_median(key, int(key.max()) + 1, weight, points, mass, tol_m, 200)
        return np.array([x, y], dtype=np.float64)
    order = np.argsort(-weight, kind="stable")
    keep = order[: int(np.searchsorted(np.cumsum(weight[order]), mass * total)) + 1]
    x, y = kernels.weiszfeld(np.ascontiguousarray(points[keep]), weight[keep] / weight[keep].sum(), tol_m, 200)
    return np.array([x, y], dtype=np.float64)


class TripLengthPrior:
    """How far trips go: a smoothed histogram of the straight-line distance between training trips' origin
    and destination segments, so that P(g | o) ∝ P(g) · h(|o − g|) (the trip-length term of Krumm &
    Horvitz's Predestination). Bins of ``bin_m`` up to the farthest pair of segments, add-one smoothed, so
    every distance keeps some probability."""

    def __init__(
        self, index: SegmentIndex, origins: NDArray[np.int64], ends: NDArray[np.int64], *, bin_m: float = 250.0
    ) -> None:
        self.index, self.bin_m = index, bin_m
        span = float(np.hypot(*(index.xy.max(axis=0) - index.xy.min(axis=0))))
        self.n_bins = max(1, int(np.ceil(span / bin_m)) + 1)
        self.counts = self._counts(origins, ends)
        self.density = self._density()

    def _counts(self, origins: NDArray[np.int64], ends: NDArray[np.int64]) -> NDArray[np.int64]:
        """(n_bins,) how many of the (n,) trips went each bin's straight-line distance."""
        xy = self.index.xy
        distance = np.hypot(*(xy[origins] - xy[ends]).T) if origins.size else np.zeros(0)
        bins = np.minimum((distance / self.bin_m).astype(np.int64), self.n_bins - 1)
        return np.bincount(bins, minlength=self.n_bins)

    def _density(self) -> NDArray[np.float64]:
        # Per unit of area: a ring of radius r holds ~r of the segments, so divide the counts by the ring's size.
        ring = np.maximum(np.arange(self.n_bins) + 0.5, 0.5)
        return (self.counts + 1.0) / ring

    def extended(self, origins: NDArray[np.int64], ends: NDArray[np.int64]) -> TripLengthPrior:
        """The prior of these (n,) trips and those this one was made of (exactly as if built of all)."""
        out = copy.copy(self)
        out.counts = self.counts + self._counts(origins, ends)
        out.density = out._density()
        return out

    def weights(self, origin: int) -> NDArray[np.float64]:
        """(m,) h(|origin − g|) for every segment g (unnormalised)."""
        distance = np.hypot(*(self.index.xy - self.index.xy[origin]).T)
        return self.density[np.minimum((distance / self.bin_m).astype(np.int64), self.n_bins - 1)]

    def apply(self, prior: NDArray[np.float64], origin: int) -> NDArray[np.float64]:
        """(m,) P(g | o) ∝ P(g) h(|o − g|), normalised (``weights`` and the product in one compiled pass: a
        trip's first point pays it)."""
        out = np.empty(prior.shape[0])
        total = kernels.trip_length_weighted(
            self.index.xy, int(origin), self.density, self.bin_m, np.ascontiguousarray(prior, dtype=np.float64), out
        )
        out /= total
        return out


def held_out_ends(n: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(kept, held) indices of n trips in time order: every fourth trip is held out, so the held-out ends
    spread over the whole period and over every driver with four trips or more; nothing is held out below
    8 trips (too few to tell the candidates apart)."""
    order = np.arange(n, dtype=np.int64)
    if n < 8:
        return order, order[:0]
    held = order % 4 == 3
    return order[~held], order[held]


@dataclass(frozen=True)
class TripEnds:
    """(n,) trips' ``origins`` and ``ends`` (segments) and their drivers ``users`` — the training or the held-out
    side of a choice of the destination prior's hyperparameters."""

    origins: NDArray[np.int64]
    ends: NDArray[np.int64]
    users: Sequence[Hashable]

    def __len__(self) -> int:
        return int(self.ends.shape[0])

    def subset(self, index: NDArray[np.int64]) -> TripEnds:
        """The trips at ``index`` (k,), in that order."""
        return TripEnds(self.origins[index], self.ends[index], [self.users[int(i)] for i in index])

    def anonymous(self) -> TripEnds:
        """The same trips without their drivers (nobody's own ends count)."""
        return TripEnds(self.origins, self.ends, [None] * len(self))


def evenly_spaced(n: int, at_most: int) -> NDArray[np.int64]:
    """Indices of at most ``at_most`` of n items, evenly spaced (all of them when n ≤ at_most)."""
    if n <= at_most:
        return np.arange(n, dtype=np.int64)
    return np.unique(np.linspace(0, n - 1, at_most).round().astype(np.int64))


def choose_bandwidth(
    network: RoadNetwork,
    index: SegmentIndex,
    train: TripEnds,
    held: TripEnds,
    *,
    candidates: Sequence[float] = BANDWIDTH_CANDIDATES,
    length: TripLengthPrior | None = None,
) -> tuple[float, dict[float, float]]:
    """The kernel bandwidth (of ``candidates``) under which the ``held`` trips' ends are likeliest given their
    origins (``end_log_probabilities`` with everyone's ``train`` ends alone), times the trip-length term
    (``length``, else built from the training trips); the smallest candidate when nothing is held out. Returns
    the choice and every candidate's mean held-out log-probability."""
    if len(held) == 0 or len(train) == 0:
        return float(candidates[0]), {}
    length = length or TripLengthPrior(index, train.origins, train.ends)
    train, held = train.anonymous(), held.anonymous()  # own ends do not count
    scores = {}
    for bandwidth in candidates:
        log_p = end_log_probabilities(network, index, train, held, (math.inf,), bandwidth_m=bandwidth, length=length)
        scores[float(bandwidth)] = float(log_p.mean())
    return max(scores, key=lambda b: scores[b]), scores


#: the weights a driver's own past ends may get against everyone's (``destination_prior``'s ``user_trust_trips``):
#: ∞ (everyone's ends alone) … 1.25 trips' worth (a driver's own, almost at once)
USER_TRUST_CANDIDATES: tuple[float, ...] = (math.inf, 80.0, 20.0, USER_TRUST_TRIPS, 1.25)


def end_log_probabilities(
    network: RoadNetwork,
    index: SegmentIndex,
    train: TripEnds,
    held: TripEnds,
    trusts: Sequence[float],
    *,
    bandwidth_m: float = KERNEL_M,
    length: TripLengthPrior | None = None,
) -> NDArray[np.float64]:
    """(k, n) log P(g_i | o_i, driver_i) of the n ``held`` trips' ends under ``destination_prior`` over the
    ``train`` ends (with their drivers), the driver's own ends weighed at each of the k ``trusts``
    (``user_trust_trips``), times the ``length`` term when given."""
    train_ends, train_users = train.ends, np.asarray(train.users, dtype=object)
    population = kernel_density(index, train_ends, bandwidth_m)
    own = {u: train_ends[train_users == u] for u in set(held.users)}
    out = np.empty((len(trusts), len(held)))
    for k, trust in enumerate(trusts):
        priors = {
            u: destination_prior(
                network, index, ends, train_ends, bandwidth_m=bandwidth_m, population_density=population,
                user_trust_trips=trust,
            )
            for u, ends in own.items()
        }  # fmt: skip
        for i, (origin, end, user) in enumerate(zip(held.origins, held.ends, held.users, strict=True)):
            prior = priors[user] if length is None else length.apply(priors[user], int(origin))
            out[k, i] = math.log(max(float(prior[int(end)]), 1e-300))
    return out


def choose_user_trust(
    network: RoadNetwork,
    index: SegmentIndex,
    train: TripEnds,
    held: TripEnds,
    *,
    bandwidth_m: float = KERNEL_M,
    length: TripLengthPrior | None = None,
    candidates: Sequence[float] = USER_TRUST_CANDIDATES,
    max_held: int = 2000,
) -> tuple[float, dict[float, float]]:
    """How much a driver's own past trip ends should count (``user_trust_trips``, of ``candidates``): the one
    under which the ``held`` trips' ends are likeliest (``end_log_probabilities``). Drivers who return to places of
    their own (homes, depots) want a small value; taxis, whose passengers choose the ends, ∞. Returns the choice
    and every candidate's mean held-out log-probability; ``USER_TRUST_TRIPS`` when nothing is held out. At most
    ``max_held`` held-out trips, evenly spaced, are scored (each costs a pass over the segments)."""
    if len(held) == 0 or len(train) == 0:
        return USER_TRUST_TRIPS, {}
    held = held.subset(evenly_spaced(len(held), max_held))
    log_p = end_log_probabilities(network, index, train, held, candidates, bandwidth_m=bandwidth_m, length=length)
    scores = {float(trust): float(row.mean()) for trust, row in zip(candidates, log_p, strict=True)}
    return max(scores, key=lambda t: scores[t]), scores


@dataclass(frozen=True)
class PriorChoice:
    """The destination prior's hyperparameters: the kernel ``bandwidth_m`` and the weight of a driver's own ends
    (``user_trust_trips``, ∞ for everyone's alone). Chosen once, by ``choose_prior`` in the training job, and
    stored with the population's weights row, so the server and ``procab evaluate`` build the same prior.
    ``held_out``: the candidates' mean held-out log-probabilities, by ``"bandwidth_m=…"`` / ``"trust=…"``."""

    bandwidth_m: float = KERNEL_M
    user_trust_trips: float = USER_TRUST_TRIPS
    held_out: dict[str, float] = field(default_factory=dict, compare=False, hash=False)


def choose_prior(
    network: RoadNetwork,
    index: SegmentIndex,
    origins: NDArray[np.int64],
    ends: NDArray[np.int64],
    users: Sequence[Hashable],
    *,
    max_held: int = 2000,
) -> PriorChoice:
    """The ``PriorChoice`` for trips in time order ((n,) origin and end segments, their drivers): every fourth
    trip held out (``held_out_ends``), the bandwidth chosen on everyone's ends (``choose_bandwidth``), then
    the weight of a driver's own ends at that bandwidth (``choose_user_trust``), both with the trip-length
    term, as served. At most ``max_held`` held-out trips, evenly spaced, are scored (each costs a pass over
    the segments per candidate)."""
    kept, held = held_out_ends(ends.shape[0])
    held = held[evenly_spaced(held.shape[0], max_held)]
    if held.shape[0] == 0:
        return PriorChoice()
    trips = TripEnds(origins, ends, list(users))
    train, held_trips = trips.subset(kept), trips.subset(held)
    length = TripLengthPrior(index, train.origins, train.ends)  # the training trips': both choices use it
    bandwidth, by_bandwidth = choose_bandwidth(network, index, train, held_trips, length=length)
    trust, by_trust = choose_user_trust(network, index, train, held_trips, bandwidth_m=bandwidth, length=length)
    held_out = {f"bandwidth_m={b:g}": v for b, v in by_bandwidth.items()}
    held_out.update({f"trust={t:g}": v for t, v in by_trust.items()})
    return PriorChoice(bandwidth, trust, held_out)


class PopulationPrior:
    """Everyone's part of the destination prior, built once from (n,) stored trips' origins and ends under a
    ``PriorChoice``: their smoothed ends (the kernel density) and how far they went (``TripLengthPrior``).
    ``for_user`` adds a driver's own ends; ``for_trip`` the trip-length term of one origin. The server and
    ``procab evaluate`` both build their priors here."""

    def __init__(
        self,
        network: RoadNetwork,
        index: SegmentIndex,
        origins: NDArray[np.int64],
        ends: NDArray[np.int64],
        choice: PriorChoice,
    ) -> None:
        self.network, self.index, self.origins, self.ends, self.choice = network, index, origins, ends, choice
        self._mass = kernel_mass(index, ends, choice.bandwidth_m)
        self.density = normalised_mass(self._mass)
        self.length = TripLengthPrior(index, origins, ends)

    def extended(self, origins: NDArray[np.int64], ends: NDArray[np.int64]) -> PopulationPrior:
        """The prior of everyone's trips this one was made of and (n,) more: the new trips' kernel mass and
        lengths added to the held ones, so a server follows a growing set of stored trips at the cost of the
        new ones alone (the same as building it of all the trips, up to rounding)."""
        out = copy.copy(self)
        out.origins, out.ends = np.concatenate([self.origins, origins]), np.concatenate([self.ends, ends])
        out._mass = self._mass + kernel_mass(self.index, ends, self.choice.bandwidth_m)
        out.density = normalised_mass(out._mass)
        out.length = self.length.extended(origins, ends)
        return out

    def for_user(self, user_ends: NDArray[np.int64]) -> NDArray[np.float64]:
        """(m,) P(g) of a driver whose own past trips ended at ``user_ends`` (everyone's ends alone when empty)."""
        return destination_prior(
            self.network, self.index, user_ends, self.ends, bandwidth_m=self.choice.bandwidth_m,
            population_density=self.density, user_trust_trips=self.choice.user_trust_trips,
        )  # fmt: skip

    def for_trip(self, user_prior: NDArray[np.float64], origin: int) -> NDArray[np.float64]:
        """(m,) P(g | origin) ∝ P(g) h(|origin − g|) from a ``for_user`` prior."""
        return self.length.apply(user_prior, origin)

    @property
    def nbytes(self) -> int:
        return int(self._mass.nbytes + self.density.nbytes + self.length.density.nbytes + self.ends.nbytes * 2)


class FittedDestinationPrior:
    """The destination prior learned from training trips, as ``evaluate``'s destination models share it: the
    ``PopulationPrior`` of the trips under ``choose_prior``'s choice (or the one given, as a training run stored
    it), each driver's own ends added. ``paths``: (n_i,) segment paths in time order; ``users[i]`` owns path i."""

    def __init__(
        self,
        network: RoadNetwork,
        index: SegmentIndex,
        paths: Sequence[NDArray[np.int64]],
        users: Sequence[Hashable],
        *,
        choice: PriorChoice | None = None,
    ) -> None:
        self.index = index
        origins = np.array([path[0] for path in paths], dtype=np.int64)
        self.ends = np.array([path[-1] for path in paths], dtype=np.int64)
        self.users = np.asarray(users, dtype=object)
        self.choice = choice if choice is not None else choose_prior(network, index, origins, self.ends, users)
        self.population = PopulationPrior(network, index, origins, self.ends, self.choice)
        self._by_user: dict[Hashable, NDArray[np.float64]] = {}  # each user's P(g) before the trip length

    @property
    def bandwidth_m(self) -> float:
        return self.choice.bandwidth_m

    @property
    def user_trust_trips(self) -> float:
        return self.choice.user_trust_trips

    def for_trip(self, origin: int, user: Hashable) -> NDArray[np.float64]:
        """(m,) P(g | origin, user) before any of the trip is seen."""
        prior = self._by_user.get(user)
        if prior is None:
            user_ends = self.ends[self.users == user] if self.users.size else self.ends[:0]
            prior = self.population.for_user(user_ends)
            if len(self._by_user) >= 4096:  # bounded: a long evaluation sees many users
                self._by_user.pop(next(iter(self._by_user)))
            self._by_user[user] = prior
        return self.population.for_trip(prior, origin)
