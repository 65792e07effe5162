"""The destination posterior (seed Eq. 15) and its answers, compiled: probabilities from the partition
functions, the geometric median (Weiszfeld), places claimed by mass, and the trip-length term."""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray


@njit(cache=True, nogil=True, fastmath=True)
def posterior_probability(
    log_prior: NDArray[np.float64],
    log_z_from_origin: NDArray[np.float64],
    log_z_from_current: NDArray[np.float64],
    out: NDArray[np.float64],
) -> None:
    """In place: ``out`` (m,) = P(g | o→x) ∝ P(g) Z(x→g) / Z(o→g), normalised (seed Eq. 15) — the exponent of
    ``models.maxent.inference.destination_log_posterior`` in two passes; 0 where Z(x→g) = 0 or P(g) = 0."""
    m = out.shape[0]
    top = -np.inf
    for g in range(m):
        current = log_z_from_current[g]
        score = -np.inf
        if current > -np.inf and current < np.inf and log_prior[g] > -np.inf:
            score = log_prior[g] + current - log_z_from_origin[g]
        out[g] = score
        if score > top:
            top = score
    total = 0.0
    for g in range(m):
        value = np.exp(out[g] - top) if out[g] > -np.inf else 0.0
        out[g] = value
        total += value
    scale = 1.0 / total
    for g in range(m):
        out[g] *= scale


@njit(cache=True, nogil=True, fastmath=True)
def weiszfeld(
    points: NDArray[np.float64], weight: NDArray[np.float64], tol: float, max_iter: int
) -> tuple[float, float]:
    """The geometric median of (n, 2) ``points`` with (n,) ``weight`` (summing to 1): Weiszfeld's iteration from
    the weighted mean until a step is shorter than ``tol``; distances floored at 1 so it never divides by 0."""
    n = points.shape[0]
    x = 0.0
    y = 0.0
    for i in range(n):
        x += weight[i] * points[i, 0]
        y += weight[i] * points[i, 1]
    for _ in range(max_iter):
        total = 0.0
        sx = 0.0
        sy = 0.0
        for i in range(n):
            dx = points[i, 0] - x
            dy = points[i, 1] - y
            d = max(np.sqrt(dx * dx + dy * dy), 1.0)
            pull = weight[i] / d
            total += pull
            sx += pull * points[i, 0]
            sy += pull * points[i, 1]
        nx = sx / total
        ny = sy / total
        step = np.sqrt((nx - x) ** 2 + (ny - y) ** 2)
        x = nx
        y = ny
        if step < tol:
            break
    return x, y


@njit(cache=True, nogil=True, fastmath=True)
def posterior_ratio(
    prior: NDArray[np.float64],
    z_from_origin: NDArray[np.float64],
    z_from_current: NDArray[np.float64],
    out: NDArray[np.float64],
) -> bool:
    """In place: ``out`` (m,) = P(g) Z(x→g) / Z(o→g), normalised (seed Eq. 15) from linear-domain partition
    functions — no logarithm, no exponential; 0 where Z(o→g) = 0. False (``out`` unusable) when the sum is
    not a positive finite number: the caller takes the log-domain way (``posterior_probability``)."""
    m = out.shape[0]
    total = 0.0
    for g in range(m):
        value = prior[g] * z_from_current[g] / z_from_origin[g] if z_from_origin[g] > 0.0 else 0.0
        out[g] = value
        total += value
    if not (total > 0.0 and total < np.inf):
        return False
    scale = 1.0 / total
    for g in range(m):
        out[g] *= scale
    return True


#: log-spaced bins of ``_heaviest_holding``'s one pass (a cell's bin: how many of them below the heaviest)
_MASS_BINS = 512


@njit(cache=True, nogil=True)
def _heaviest_holding(cells: NDArray[np.int64], weight: NDArray[np.float64], target: float) -> NDArray[np.int64]:
    """The fewest of ``cells`` (n,), heaviest first by ``weight``, whose weights add up to ``target`` (all of
    them when they cannot): the prefix of a descending sort, found without sorting them all (numba's sort of
    5,000 cells cost half of a live update's best guess). One pass bins the cells by log weight; the bins
    above the one where the running total reaches ``target`` are kept whole, and only that bin is sorted.
    The cells come back as kept: whole bins in index order, then the boundary bin's, heaviest first."""
    n = cells.shape[0]
    if n == 0:
        return cells
    top = 0.0
    bottom = np.inf
    for j in range(n):
        w = weight[cells[j]]
        top = max(top, w)
        bottom = min(bottom, w)
    log_top = np.log(top)
    span = log_top - np.log(bottom)
    scale = (_MASS_BINS - 1) / span if span > 0.0 else 0.0
    bins = np.empty(n, dtype=np.int64)
    held = np.zeros(_MASS_BINS)
    for j in range(n):
        b = min(int((log_top - np.log(weight[cells[j]])) * scale), _MASS_BINS - 1)
        bins[j] = b
        held[b] += weight[cells[j]]
    cumulative = 0.0
    boundary = _MASS_BINS - 1
    for b in range(_MASS_BINS):
        if cumulative + held[b] >= target:
            boundary = b
            break
        cumulative += held[b]
    out = np.empty(n, dtype=np.int64)
    kept = 0
    inside = 0
    for j in range(n):
        if bins[j] < boundary:
            out[kept] = cells[j]
            kept += 1
        elif bins[j] == boundary:
            inside += 1
    edge = np.empty(inside, dtype=np.int64)
    inside = 0
    for j in range(n):
        if bins[j] == boundary:
            edge[inside] = cells[j]
            inside += 1
    edge = edge[np.argsort(-weight[edge])]
    for j in range(edge.shape[0]):  # reach the target in the boundary bin, heaviest first
        out[kept] = edge[j]
        kept += 1
        cumulative += weight[edge[j]]
        if cumulative >= target:
            break
    return out[:kept]


@njit(cache=True, nogil=True)
def pooled_median(
    cells: NDArray[np.int64],
    n_cells: int,
    probability: NDArray[np.float64],
    xy: NDArray[np.float64],
    mass: float,
    tol: float,
    max_iter: int,
) -> tuple[float, float]:
    """The geometric median of (m,) ``probability`` over (m, 2) points ``xy`` pooled into ``cells`` (m,) < n_cells,
    each cell at its probability-weighted centroid, over the heaviest cells holding ``mass`` of the total
    (``models.maxent.destinations.point_estimate``). Cells lighter than (1 − mass)·total / n_used are never
    among those kept (together they weigh less than the dropped share), so only the others are sorted."""
    weight = np.zeros(n_cells)
    sx = np.zeros(n_cells)
    sy = np.zeros(n_cells)
    total = 0.0
    for i in range(cells.shape[0]):
        c = cells[i]
        p = probability[i]
        weight[c] += p
        sx[c] += p * xy[i, 0]
        sy[c] += p * xy[i, 1]
        total += p
    used = 0
    for c in range(n_cells):
        if weight[c] > 0.0:
            used += 1
    floor = (1.0 - mass) * total / max(used, 1)
    heavy = np.empty(used, dtype=np.int64)
    n = 0
    for c in range(n_cells):
        if weight[c] > 0.0 and weight[c] >= floor:
            heavy[n] = c
            n += 1
    order = _heaviest_holding(heavy[:n], weight, mass * total)
    kept = order.shape[0]
    points = np.empty((kept, 2))
    share = np.empty(kept)
    held = 0.0
    for j in range(kept):
        c = order[j]
        points[j, 0] = sx[c] / weight[c]
        points[j, 1] = sy[c] / weight[c]
        held += weight[c]
    for j in range(kept):
        share[j] = weight[order[j]] / held
    return weiszfeld(points, share, tol, max_iter)


@njit(cache=True, nogil=True)
def claim_places(
    probability: NDArray[np.float64],
    xy: NDArray[np.float64],
    lonlat: NDArray[np.float64],
    radius: float,
    grid_origin: NDArray[np.float64],
    grid_shape: NDArray[np.int64],
    cell_start: NDArray[np.int64],
    cell_items: NDArray[np.int64],
    k: int,
    place_of: NDArray[np.int64],
    tops: NDArray[np.int64],
    totals: NDArray[np.float64],
    locations: NDArray[np.float64],
) -> int:
    """Greedy places: up to ``k`` times, the most probable point not yet claimed (the lowest index among
    equals) claims every unclaimed point within ``radius`` of it — found through a grid of square cells of
    side ``radius`` (cell c = i·ny + j of ``grid_shape`` (nx, ny) from ``grid_origin`` holds the points
    ``cell_items[cell_start[c]:cell_start[c + 1]]``), so only the 3 × 3 cells around it are looked at. One
    scan of the unclaimed points per place, no sort. ``place_of`` (m,) must arrive filled with −1 and gets
    each claimed point's place; place p's head, probability mass and probability-weighted mean (lon, lat)
    go to ``tops[p]``, ``totals[p]``, ``locations[p]`` (the head's own when the mass is 0). Returns how many
    places were made (fewer than k only when every point is claimed)."""
    m = probability.shape[0]
    nx, ny = grid_shape[0], grid_shape[1]
    r2 = radius * radius
    found = 0
    while found < k:
        top, best = -1, -np.inf
        for s in range(m):
            if place_of[s] < 0 and probability[s] > best:
                top, best = s, probability[s]
        if top < 0:
            break
        x, y = xy[top, 0], xy[top, 1]
        ci = int((x - grid_origin[0]) / radius)
        cj = int((y - grid_origin[1]) / radius)
        total, lon, lat = 0.0, 0.0, 0.0
        for i in range(max(ci - 1, 0), min(ci + 2, nx)):
            for j in range(max(cj - 1, 0), min(cj + 2, ny)):
                c = i * ny + j
                for q in range(cell_start[c], cell_start[c + 1]):
                    s = cell_items[q]
                    if place_of[s] >= 0:
                        continue
                    dx, dy = xy[s, 0] - x, xy[s, 1] - y
                    if dx * dx + dy * dy <= r2:
                        place_of[s] = found
                        w = probability[s]
                        total += w
                        lon += w * lonlat[s, 0]
                        lat += w * lonlat[s, 1]
        tops[found] = top
        totals[found] = total
        if total > 0.0:
            locations[found, 0], locations[found, 1] = lon / total, lat / total
        else:
            locations[found, 0], locations[found, 1] = lonlat[top, 0], lonlat[top, 1]
        found += 1
    return found


@njit(cache=True, nogil=True, fastmath=True)
def trip_length_weighted(
    xy: NDArray[np.float64],
    origin: int,
    density: NDArray[np.float64],
    bin_m: float,
    prior: NDArray[np.float64],
    out: NDArray[np.float64],
) -> float:
    """``out`` (m,) = prior · h(|xy − xy[origin]|) with h = ``density`` (n_bins,) over distance bins of ``bin_m``
    (the last bin takes every longer distance), in one pass; returns its sum
    (``models.maxent.destinations.TripLengthPrior``)."""
    x0, y0 = xy[origin, 0], xy[origin, 1]
    last = density.shape[0] - 1
    total = 0.0
    for i in range(prior.shape[0]):
        dx, dy = xy[i, 0] - x0, xy[i, 1] - y0
        b = min(int(np.sqrt(dx * dx + dy * dy) / bin_m), last)
        value = prior[i] * density[b]
        out[i] = value
        total += value
    return total
