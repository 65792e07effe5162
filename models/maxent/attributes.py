"""Drivers described by their attributes (seed section 3.5, first approach): reward features crossed with what
is known about a driver, learned from everybody's trips.

A driver's attributes (``users import`` columns: an age, a vehicle, a licence year) are encoded as levels:
a numeric column is cut into quantile bands, a categorical one keeps its levels (levels held by too few
drivers are pooled as ``other``). Driver u's weights are

    θ_u = θ_0 + Σ_j P E_j[l_j(u)]

where l_j(u) is u's level of column j, E_j (levels × c) the effect of each level on c chosen road features
("motorway km × age band") and P puts them in their places among the d features. A missing value adds
nothing. Writing z_u for the one-hot indicators of u's levels (L,), θ_u = θ_0 + P Eᵀ z_u is linear in
φ = (θ_0, E), so trip i's log-likelihood (seed Eq. 6) under θ_u has the score (f̃_i − E_θu[f]) mapped by
that linear map: the fit is a convex MaxEnt problem in φ, solved by Fisher scoring (one factorisation per
distinct level combination per iteration) under Gaussian priors — N(0, I/l2) on θ_0 as the population's,
N(0, I/effect_strength) on every effect, so attributes that do not move anyone's choices stay near zero.

A driver with no trips is served θ_u from their attributes alone.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.maxent.graph import TurnGraph
from models.maxent.learning import score_covariance
from models.maxent.likelihood import TripData, likelihood_terms, margin_start, trip_log_likelihoods
from models.maxent.margin import MARGIN, SAFETY, certify_shift, within

#: numeric attributes are cut into at most this many quantile bands
BANDS = 4
#: a categorical level held by fewer drivers than this is pooled with the rest as ``other``
MIN_LEVEL_DRIVERS = 3
#: the road features attribute effects are learned on, by default (those present in the graph)
ATTRIBUTE_FEATURES = (
    "time_min",
    "km_motorway",
    "km_trunk",
    "km_primary",
    "km_secondary",
    "turn_left",
    "turn_right",
    "turn_u",
    "signals",
    "constant",
)
#: prior strength of every effect, in trips, when none is chosen (a training chooses among ``STRENGTHS``)
EFFECT_STRENGTH = 10.0
OTHER = "other"
#: the key of a driver with no known level in any column (served as if they had no attributes)
NO_LEVELS = "-"
#: a column is numeric when at least this share of its present values are numbers (the rest count as missing)
NUMERIC_SHARE = 0.9
_MISSING = ("", "nan", "none", "null", "na", "n/a")


def _number(value: Any) -> float | None:
    """The value as a finite float, or None."""
    if isinstance(value, bool):
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def _missing(value: Any) -> bool:
    return value is None or (isinstance(value, str) and value.strip().lower() in _MISSING)


def _fmt(x: float) -> str:
    return f"{x:g}"


@dataclass(frozen=True)
class Column:
    """One attribute column's levels: ``kind`` "numeric" (``edges`` the interior band edges, ascending: band
    k holds edges[k−1] ≤ x < edges[k]) or "categorical" (``levels`` the values kept, then ``other``)."""

    name: str
    kind: str
    levels: tuple[str, ...]
    edges: tuple[float, ...] = ()

    def level(self, value: Any) -> int:
        """The level index of a raw value; −1 when it is missing (or a numeric column's value is no number)."""
        if _missing(value):
            return -1
        if self.kind == "numeric":
            number = _number(value)
            return -1 if number is None else int(np.searchsorted(np.asarray(self.edges), number, side="right"))
        text = str(value).strip()
        if text in self.levels:
            return self.levels.index(text)
        return self.levels.index(OTHER) if OTHER in self.levels else -1


@dataclass(frozen=True)
class AttributeEncoding:
    """The levels of the attribute columns a model uses; ``n_levels`` L indicators in column order."""

    columns: tuple[Column, ...]

    @property
    def n_levels(self) -> int:
        return sum(len(c.levels) for c in self.columns)

    @property
    def level_names(self) -> list[str]:
        """(L,) "column=level" for every indicator."""
        return [f"{c.name}={level}" for c in self.columns for level in c.levels]

    def indicators(self, attributes: Mapping[str, Any]) -> NDArray[np.float64]:
        """(L,) the one-hot indicators of a driver's levels (all zero for a column they have no value for)."""
        z = np.zeros(self.n_levels)
        offset = 0
        for column in self.columns:
            k = column.level(attributes.get(column.name))
            if k >= 0:
                z[offset + k] = 1.0
            offset += len(column.levels)
        return z

    def key(self, attributes: Mapping[str, Any]) -> str:
        """The canonical name of a driver's level combination ("age=30–45;vehicle=van"; "-" for none known):
        drivers with the same key have the same weights."""
        parts = []
        for column in self.columns:
            k = column.level(attributes.get(column.name))
            if k >= 0:
                parts.append(f"{column.name}={column.levels[k]}")
        return ";".join(parts) or NO_LEVELS

    def to_json(self) -> dict[str, Any]:
        columns = [
            {"name": c.name, "kind": c.kind, "levels": list(c.levels), "edges": list(c.edges)} for c in self.columns
        ]
        return {"columns": columns}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> AttributeEncoding:
        return cls(
            tuple(
                Column(c["name"], c["kind"], tuple(c["levels"]), tuple(float(e) for e in c.get("edges", ())))
                for c in data["columns"]
            )
        )


def fit_encoding(
    records: Sequence[Mapping[str, Any]], columns: Sequence[str], *, bands: int = BANDS
) -> AttributeEncoding:
    """The levels of ``columns`` over every known driver's attributes (``records``, one mapping per driver,
    drivers without trips included). A column whose present values are numbers (``NUMERIC_SHARE`` of them;
    the others then count as missing), with more distinct values than ``bands``, is numeric, cut at its
    quantiles into ``bands`` bands of about equal drivers; any other column is categorical. Raises
    ``ValueError`` for a column no driver has a value for."""
    out = []
    for name in columns:
        values = [r.get(name) for r in records if not _missing(r.get(name))]
        if not values:
            raise ValueError(f"attribute {name!r}: no user has a value for it")
        numbers = [x for x in (_number(v) for v in values) if x is not None]
        if len(numbers) >= NUMERIC_SHARE * len(values) and len(set(numbers)) > bands:
            xs = np.asarray(numbers, dtype=np.float64)
            edges = tuple(sorted({float(e) for e in np.quantile(xs, np.arange(1, bands) / bands)}))
            bounds = [_fmt(e) for e in edges]
            labels = [f"<{bounds[0]}"] + [f"{a}–{b}" for a, b in itertools.pairwise(bounds)]
            labels.append(f"≥{bounds[-1]}")
            out.append(Column(name, "numeric", tuple(labels), edges))
            continue
        counts = Counter(str(v).strip() for v in values)
        kept = sorted(level for level, n in counts.items() if n >= MIN_LEVEL_DRIVERS)
        if len(kept) < len(counts):
            kept.append(OTHER)
        out.append(Column(name, "categorical", tuple(kept)))
    return AttributeEncoding(tuple(out))


@dataclass(frozen=True)
class AttributeWeights:
    """θ_0 (d,), the effects (L, c) of every level on the ``crossed`` (c,) feature indices, and the fit's
    iterations. ``theta(z)`` is a driver's θ from their (L,) indicators."""

    theta0: NDArray[np.float64]
    effects: NDArray[np.float64]
    crossed: NDArray[np.int64]
    n_iter: int
    converged: bool

    def theta(self, indicators: NDArray[np.float64]) -> NDArray[np.float64]:
        out = np.array(self.theta0, dtype=np.float64)
        out[self.crossed] += np.asarray(indicators, dtype=np.float64) @ self.effects
        return out

    def certified_theta(self, graph: TurnGraph, indicators: NDArray[np.float64]) -> NDArray[np.float64]:
        """(d,) ``theta(z)`` inside the convergence margin: a combination of levels no training driver had adds
        effects that were never checked together, so when its certified ρ exceeds the margin its per-decision
        ``constant`` weight is lowered until it does not (ρ scales by e^shift;
        ``models.maxent.margin.certify_shift``)."""
        theta = self.theta(indicators)
        shift = certify_shift(graph.network, graph.rewards(theta), ordering=graph.ordering)
        if shift < 0.0:
            theta[graph.feature_names.index("constant")] += shift
        return theta

    def to_json(self) -> dict[str, Any]:
        return {"effects": [[round(float(x), 8) for x in row] for row in self.effects],
                "crossed": [int(i) for i in self.crossed]}  # fmt: skip


def crossed_features(graph: TurnGraph, names: Sequence[str] | None = None) -> NDArray[np.int64]:
    """(c,) the indices of the named features (default ``ATTRIBUTE_FEATURES`` that the graph has); unknown
    names raise ``ValueError``."""
    if names is None:
        names = [n for n in ATTRIBUTE_FEATURES if n in graph.feature_names]
    unknown = [n for n in names if n not in graph.feature_names]
    if unknown:
        raise ValueError(f"unknown features: {', '.join(unknown)} (known: {', '.join(graph.feature_names)})")
    if not names:
        raise ValueError("cross at least one feature with the attributes")
    return np.array([graph.feature_names.index(n) for n in names], dtype=np.int64)


class _Objective:
    """J(φ) = Σ_i w_i log P(ζ_i | θ_{u(i)}) / Σ w − ½ (l2/n) ‖θ_0‖² − ½ (s/n) ‖E‖², its per-trip scores in φ and
    what Fisher scoring needs; None outside the convergence margin for some combination of levels."""

    def __init__(
        self,
        graph: TurnGraph,
        trips: TripData,
        cells: NDArray[np.int64],
        indicators: NDArray[np.float64],
        crossed: NDArray[np.int64],
        l2: float,
        strength: float,
    ) -> None:
        self.graph, self.trips, self.indicators, self.crossed = graph, trips, indicators, crossed
        self.members = [np.nonzero(cells == c)[0] for c in range(indicators.shape[0])]
        self.d, self.levels, self.c = graph.n_features, indicators.shape[1], crossed.shape[0]
        n = float(trips.weights.sum())
        self.weights = trips.weights / n
        self.penalty = np.concatenate([np.full(self.d, l2 / n), np.full(self.levels * self.c, strength / n)])

    def unpack(self, phi: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return phi[: self.d], phi[self.d :].reshape(self.levels, self.c)

    def __call__(self, phi: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]] | None:
        theta0, effects = self.unpack(phi)
        scores = np.zeros((self.trips.n_trips, phi.shape[0]))
        value = 0.0
        for c, index in enumerate(self.members):
            if index.shape[0] == 0:
                continue
            theta = theta0.copy()
            theta[self.crossed] += self.indicators[c] @ effects
            if not within(self.graph.ordering, self.graph.rewards(theta), MARGIN * (1.0 - SAFETY)):
                return None
            own = self.trips.subset(index)
            mean, residuals = likelihood_terms(self.graph, theta, own)
            if residuals is None or not math.isfinite(mean):
                return None
            value += mean * float(own.weights.sum()) / float(self.trips.weights.sum())
            scores[index, : self.d] = residuals
            scores[index, self.d :] = np.einsum("l,nj->nlj", self.indicators[c], residuals[:, self.crossed]).reshape(
                index.shape[0], -1
            )
        value -= 0.5 * float(self.penalty @ phi**2)
        return value, scores


def fit_attribute_weights(
    graph: TurnGraph,
    trips: TripData,
    cells: NDArray[np.int64],
    indicators: NDArray[np.float64],
    *,
    crossed: NDArray[np.int64],
    start: NDArray[np.float64],
    l2: float = 1.0,
    strength: float = EFFECT_STRENGTH,
    max_iter: int = 50,
    tol: float = 1e-4,
) -> AttributeWeights:
    """Fit θ_0 and the attribute effects by Fisher scoring. ``cells`` (n,) each trip's level combination
    (its driver's), ``indicators`` (C, L) every combination's one-hot levels, ``crossed`` (c,) the features
    the effects act on, ``start`` (d,) θ_0's start (the population's fit; effects start at 0), ``l2`` the
    prior strength on θ_0 (as the population's), ``strength`` on every effect, both in trips.

    Newton steps with the empirical Fisher information in φ (the covariance of the per-trip scores mapped
    into φ) plus the priors, Levenberg damping and a backtracking line search that refuses any φ putting a
    combination's θ outside the convergence margin. Converged when the gradient's max-norm per trip is
    below ``tol`` or an iteration gains less than a tenth of it."""
    indicators = np.asarray(indicators, dtype=np.float64)
    cells = np.asarray(cells, dtype=np.int64)
    if cells.shape != (trips.n_trips,) or cells.min(initial=0) < 0 or cells.max(initial=0) >= indicators.shape[0]:
        raise ValueError("cells must give every trip a combination of levels in 0..C−1")
    objective = _Objective(graph, trips, cells, indicators, crossed, l2, strength)
    start = margin_start(graph, np.asarray(start, dtype=np.float64))
    phi = np.concatenate([start, np.zeros(indicators.shape[1] * crossed.shape[0])])
    current = objective(phi)
    if current is None:
        raise ValueError("the start is outside the convergence margin")
    value, scores = current
    damping: float | None = None
    converged, iteration = False, 0
    for iteration in range(1, max_iter + 1):
        gradient = objective.weights @ scores - objective.penalty * phi
        if float(np.max(np.abs(gradient))) <= tol:
            converged, iteration = True, iteration - 1
            break
        fisher = score_covariance(scores, objective.weights)
        curvature = fisher + np.diag(objective.penalty + 1e-10)
        if damping is None:  # on the likelihood's scale (a strong prior's curvature would freeze every step)
            damping = 0.1 * float(np.trace(fisher)) / phi.shape[0]
        step = np.linalg.solve(curvature + damping * np.eye(phi.shape[0]), gradient)
        decrease = float(gradient @ step)
        accepted = None
        length = 1.0
        for _ in range(12):
            trial = objective(phi + length * step)
            if trial is not None and trial[0] >= value + 1e-4 * length * decrease:
                accepted = trial
                break
            length *= 0.5
        if accepted is None:
            converged = decrease <= 1e-9 * max(abs(value), 1.0)
            break
        gain = accepted[0] - value
        phi = phi + length * step
        value, scores = accepted
        damping = damping / 3.0 if length == 1.0 else damping * 2.0
        if gain <= 0.1 * tol:
            converged = True
            break
    theta0, effects = objective.unpack(phi)
    return AttributeWeights(theta0.copy(), effects.copy(), np.asarray(crossed, dtype=np.int64), iteration, converged)


def encode_drivers(
    encoding: AttributeEncoding, attributes: Sequence[Mapping[str, Any]]
) -> tuple[NDArray[np.int64], NDArray[np.float64], list[str]]:
    """Each driver's combination index (u,), the distinct combinations' (C, L) indicators and their keys."""
    keys: dict[str, int] = {}
    rows: list[NDArray[np.float64]] = []
    out = np.empty(len(attributes), dtype=np.int64)
    for u, record in enumerate(attributes):
        key = encoding.key(record)
        if key not in keys:
            keys[key] = len(rows)
            rows.append(encoding.indicators(record))
        out[u] = keys[key]
    width = encoding.n_levels
    return out, (np.vstack(rows) if rows else np.zeros((0, width))), list(keys)


#: effect prior strengths (trips) a training chooses from by held-out drivers; the last keeps effects at ~0
STRENGTHS = (10.0, 100.0, 1000.0, 1e9)


def choose_strength(
    graph: TurnGraph,
    trips: TripData,
    drivers: NDArray[np.int64],
    driver_cells: NDArray[np.int64],
    indicators: NDArray[np.float64],
    *,
    crossed: NDArray[np.int64],
    start: NDArray[np.float64],
    strengths: Sequence[float] = STRENGTHS,
    folds: int = 3,
    rng: np.random.Generator,
    l2: float = 1.0,
    max_iter: int = 30,
) -> tuple[float, dict[float, float]]:
    """The effect strength with the best log-likelihood per trip of held-out *drivers* (``folds`` folds of
    whole drivers: what the effects are for is a driver whose trips the fit has not seen), and every
    strength's score. The strongest (1e9 trips) is the population's θ alone: attributes that say nothing
    about how anybody drives are then switched off rather than fitted to noise. ``drivers`` (n,) each trip's
    driver 0..u−1, ``driver_cells`` (u,) each driver's combination."""
    n_drivers = int(drivers.max()) + 1
    fold_of = rng.permutation(n_drivers) % max(2, min(folds, n_drivers))
    totals = dict.fromkeys((float(s) for s in strengths), 0.0)
    count = 0.0
    for fold in range(int(fold_of.max()) + 1):
        held = fold_of[drivers] == fold
        if not held.any() or held.all():
            continue
        train, test = trips.subset(np.nonzero(~held)[0]), trips.subset(np.nonzero(held)[0])
        cells = driver_cells[drivers]
        count += float(test.weights.sum())
        for strength in totals:
            fitted = fit_attribute_weights(
                graph, train, cells[~held], indicators, crossed=crossed, start=start, l2=l2, strength=strength,
                max_iter=max_iter,
            )  # fmt: skip
            for c in np.unique(cells[held]):
                index = np.nonzero(cells[held] == c)[0]
                part = test.subset(index)
                theta = fitted.certified_theta(graph, indicators[c])
                totals[strength] += float(part.weights @ trip_log_likelihoods(graph, theta, part))
    scores = {s: v / max(count, 1.0) for s, v in totals.items()}
    return max(scores, key=lambda s: scores[s]), scores


def missing_columns(records: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> list[str]:
    """The ``columns`` no record has a value for (in order)."""
    return [name for name in columns if not any(not _missing(r.get(name)) for r in records)]


@dataclass(frozen=True)
class AttributeFit:
    """A fitted attribute model, ready to serve: the encoding, the fitted weights, θ of every combination of
    levels some known driver has (by ``AttributeEncoding.key``; none for ``NO_LEVELS``), each known driver's
    combination key (drivers with no known level left out), the effect strength chosen and every strength's
    held-out score."""

    encoding: AttributeEncoding
    weights: AttributeWeights
    theta: dict[str, NDArray[np.float64]]
    key_of: dict[Any, str]
    strength: float
    scores: dict[float, float]


def fit_attributes(
    graph: TurnGraph,
    trips: TripData,
    trip_drivers: Sequence[Any],
    known: Mapping[Any, Mapping[str, Any]],
    columns: Sequence[str],
    *,
    start: NDArray[np.float64],
    features: Sequence[str] | None = None,
    l2: float = 1.0,
    rng: np.random.Generator,
    max_iter: int = 50,
    strengths: Sequence[float] = STRENGTHS,
) -> AttributeFit:
    """The whole attribute model from trips (``trip_drivers`` (n,) names each trip's driver) and every known
    driver's attributes (``known``, drivers without trips included: their combinations are served too): the
    encoding over all known drivers (``fit_encoding``), the effect strength by held-out drivers
    (``choose_strength``), the fit (``fit_attribute_weights``) and each combination's certified θ.
    ``features``: the crossed road features (default ``ATTRIBUTE_FEATURES``); ``strengths``: the candidates (one:
    that strength, nothing chosen). Raises ``ValueError`` for a column no driver has or an unknown feature."""
    crossed = crossed_features(graph, features)
    encoding = fit_encoding(list(known.values()), columns)
    drivers = list(dict.fromkeys(trip_drivers))
    seen = set(drivers)
    everyone = drivers + [u for u in known if u not in seen]
    cell_of, indicators, keys = encode_drivers(encoding, [known.get(u, {}) for u in everyone])
    index = {u: i for i, u in enumerate(everyone)}
    owner = np.array([index[u] for u in trip_drivers], dtype=np.int64)
    strength, scores = float(strengths[0]), dict[float, float]()
    if len(strengths) > 1:
        strength, scores = choose_strength(
            graph, trips, owner, cell_of[: len(drivers)], indicators, crossed=crossed, start=start,
            strengths=strengths, rng=rng, l2=l2,
        )  # fmt: skip
    fitted = fit_attribute_weights(
        graph, trips, cell_of[owner], indicators, crossed=crossed, start=start, l2=l2, strength=strength,
        max_iter=max_iter,
    )  # fmt: skip
    theta = {key: fitted.certified_theta(graph, indicators[c]) for c, key in enumerate(keys) if key != NO_LEVELS}
    key_of = {u: keys[cell_of[i]] for u, i in index.items() if keys[cell_of[i]] in theta}
    return AttributeFit(encoding, fitted, theta, key_of, strength, scores)
