"""Candidate positions of GPS points on road segments: a grid over the segments' polyline pieces and the
compiled search for the closest pieces within a radius."""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from models.network.geo import LocalProjection
from models.network.roads import RoadNetwork


class SegmentGeometryIndex:
    """Every polyline piece of every segment in local metres, with a k-d tree over piece midpoints."""

    def __init__(self, network: RoadNetwork) -> None:
        self.network = network
        points = network.geometry_lonlat
        self.centre = points.mean(axis=0)
        projection = LocalProjection(float(self.centre[0]), float(self.centre[1]))
        self.to_xy = projection.to_xy
        self.to_lonlat = projection.to_lonlat
        xy = self.to_xy(points)
        offsets = network.geometry_offsets
        counts = np.diff(offsets) - 1
        self.piece_segment = np.repeat(np.arange(network.n_segments), counts)
        first = np.ones(points.shape[0], dtype=bool)
        first[offsets[1:-1] - 1] = False  # a segment's last point starts no piece
        first[-1] = False
        starts = np.nonzero(first)[0]
        self.piece_a = xy[starts]
        self.piece_b = xy[starts + 1]
        piece_length = np.linalg.norm(self.piece_b - self.piece_a, axis=1)
        # Distance along the segment where each piece starts (segment lengths are haversine; these are local
        # metres, so offsets are rescaled to the segment's length).
        cumulative = np.cumsum(piece_length) - piece_length
        seg_first_piece = np.concatenate([[0], np.cumsum(counts)])[:-1]
        local_length = np.add.reduceat(piece_length, seg_first_piece)
        self.piece_offset = cumulative - np.repeat(cumulative[seg_first_piece], counts)
        self.piece_length = piece_length
        self.scale = np.where(local_length > 0, network.length_m / np.maximum(local_length, 1e-9), 1.0)
        self.tree = cKDTree((self.piece_a + self.piece_b) / 2.0)
        self.max_half_piece = float(piece_length.max() / 2.0) if piece_length.size else 0.0
        self._grids: dict[float, tuple[float, float, int, NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]] = {}
        self._best = np.full(network.n_segments, np.inf)
        self._best_piece = np.zeros(network.n_segments, dtype=np.int64)

    def _grid(self, cell_m: float) -> tuple[float, float, int, NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
        """A uniform grid over the pieces, built once per cell size (matching and snapping use different
        radii): origin x, y, columns, sorted cell keys, CSR offsets, piece ids. A piece is listed in every
        cell its bounding box touches."""
        grid = self._grids.get(cell_m)
        if grid is None:
            lo = np.minimum(self.piece_a, self.piece_b)
            hi = np.maximum(self.piece_a, self.piece_b)
            origin = lo.min(axis=0) - cell_m
            first = np.floor((lo - origin) / cell_m).astype(np.int64)
            last = np.floor((hi - origin) / cell_m).astype(np.int64)
            columns = int(last[:, 0].max()) + 2
            keys, pieces = cell_pairs(first, last, columns)
            order = np.argsort(keys, kind="stable")
            keys, pieces = keys[order], pieces[order]
            unique, start = np.unique(keys, return_index=True)
            offsets = np.append(start, keys.shape[0]).astype(np.int64)
            grid = (float(origin[0]), float(origin[1]), columns, unique, offsets, pieces)
            self._grids[cell_m] = grid
        return grid

    def candidates(
        self, point_xy: NDArray[np.float64], radius_m: float, limit: int
    ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Up to ``limit`` segments within ``radius_m`` of a point, closest first: (segments, offsets along
        each segment in metres, distances, projected points (c, 2) in local metres). Compiled, over a grid
        of ``radius_m`` cells."""
        return self._search(point_xy, radius_m, limit, 1.0)[:4]

    def _search(
        self, point_xy, radius_m: float, limit: int, sigma_m: float
    ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """``candidates`` and their Gaussian log emissions with σ = ``sigma_m`` (c,): one compiled call."""
        origin_x, origin_y, columns, keys, offsets, pieces = self._grid(radius_m)
        return nearby_candidates(
            float(point_xy[0]),
            float(point_xy[1]),
            radius_m,
            limit,
            origin_x,
            origin_y,
            columns,
            keys,
            offsets,
            pieces,
            self.piece_a,
            self.piece_b,
            self.piece_segment,
            self.piece_offset,
            self.piece_length,
            self.scale,
            self.network.length_m,
            self._best,
            self._best_piece,
            sigma_m,
        )


@njit(cache=True)
def cell_pairs(
    first: NDArray[np.int64], last: NDArray[np.int64], columns: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(cell key, piece) for every grid cell a piece's bounding box touches."""
    total = 0
    for p in range(first.shape[0]):
        total += (last[p, 0] - first[p, 0] + 1) * (last[p, 1] - first[p, 1] + 1)
    keys = np.empty(total, dtype=np.int64)
    pieces = np.empty(total, dtype=np.int64)
    k = 0
    for p in range(first.shape[0]):
        for cx in range(first[p, 0], last[p, 0] + 1):
            for cy in range(first[p, 1], last[p, 1] + 1):
                keys[k] = cy * columns + cx
                pieces[k] = p
                k += 1
    return keys, pieces


@njit(cache=True, nogil=True)
def nearby_candidates(
    x: float,
    y: float,
    radius: float,
    limit: int,
    origin_x: float,
    origin_y: float,
    columns: int,
    cell_keys: NDArray[np.int64],
    cell_offsets: NDArray[np.int64],
    cell_pieces: NDArray[np.int64],
    piece_a: NDArray[np.float64],
    piece_b: NDArray[np.float64],
    piece_segment: NDArray[np.int64],
    piece_offset: NDArray[np.float64],
    piece_length: NDArray[np.float64],
    scale: NDArray[np.float64],
    length_m: NDArray[np.float64],
    best: NDArray[np.float64],
    best_piece: NDArray[np.int64],
    sigma: float,
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The candidate search of ``SegmentGeometryIndex.candidates`` over the 3×3 cells around the point, and
    each candidate's Gaussian log emission −½(d/σ)² − log(σ√(2π)). ``best``/``best_piece`` (m,) are scratch
    space, left as found (+inf)."""
    cx = int(np.floor((x - origin_x) / radius))
    cy = int(np.floor((y - origin_y) / radius))
    touched = [np.int64(0)][:0]  # an empty, typed list
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            key = (cy + dy) * columns + (cx + dx)
            at = np.searchsorted(cell_keys, key)
            if at >= cell_keys.shape[0] or cell_keys[at] != key:
                continue
            for q in range(cell_offsets[at], cell_offsets[at + 1]):
                p = cell_pieces[q]
                ax, ay = piece_a[p, 0], piece_a[p, 1]
                bx, by = piece_b[p, 0], piece_b[p, 1]
                ux, uy = bx - ax, by - ay
                length_sq = max(ux * ux + uy * uy, 1e-12)
                t = min(max(((x - ax) * ux + (y - ay) * uy) / length_sq, 0.0), 1.0)
                px, py = ax + t * ux, ay + t * uy
                d = np.sqrt((px - x) ** 2 + (py - y) ** 2)
                if d > radius:
                    continue
                s = piece_segment[p]
                if d < best[s]:
                    if best[s] == np.inf:
                        touched.append(s)
                    best[s] = d
                    best_piece[s] = p
    n = len(touched)
    order_keys = np.empty(n)
    segs = np.empty(n, dtype=np.int64)
    for i in range(n):
        segs[i] = touched[i]
        order_keys[i] = best[touched[i]]
    order = np.argsort(order_keys, kind="mergesort")
    count = min(n, limit)
    out_seg = np.empty(count, dtype=np.int64)
    out_offset = np.empty(count)
    out_distance = np.empty(count)
    out_projected = np.empty((count, 2))
    out_emission = np.empty(count)
    log_norm = np.log(sigma * np.sqrt(2.0 * np.pi))
    for i in range(count):
        s = segs[order[i]]
        p = best_piece[s]
        ax, ay = piece_a[p, 0], piece_a[p, 1]
        ux, uy = piece_b[p, 0] - ax, piece_b[p, 1] - ay
        length_sq = max(ux * ux + uy * uy, 1e-12)
        t = min(max(((x - ax) * ux + (y - ay) * uy) / length_sq, 0.0), 1.0)
        out_seg[i] = s
        out_distance[i] = best[s]
        out_emission[i] = -0.5 * (best[s] / sigma) ** 2 - log_norm
        out_projected[i, 0] = ax + t * ux
        out_projected[i, 1] = ay + t * uy
        out_offset[i] = min((piece_offset[p] + t * piece_length[p]) * scale[s], length_m[s])
    for i in range(n):
        best[segs[i]] = np.inf
    return out_seg, out_offset, out_distance, out_projected, out_emission
