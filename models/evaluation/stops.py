"""Synthetic 1 Hz drives that stop for minutes and leave the map, with the GPS a parked phone shows.

A drive follows a known segment path at a steady speed, one fix a second with N(0, σ) noise, and on the way:

- **stops** (``Stop``): the car stands still for minutes on the road or, with ``wander_m``, turns off it into a
  car park the map does not have, wanders there and comes back to the same place; meanwhile the fix drifts
  (a slow random walk of ~8 m) and multipath throws it 20–80 m away for a few seconds at a time;
- **detours** (``Detour``): the car leaves the road for a lane the map lacks, ``fixes`` seconds out and back,
  reaching ``reach_m`` from the road.

The path driven on the map is the whole ``path`` (stops and detours come back to where they left it), so a
matcher should return it in one piece. Arrays in, arrays out; coordinates are [lon, lat] and seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.evaluation.drivers import sample_od_pairs
from models.network.features import travel_time_s
from models.network.geo import EARTH_RADIUS_M, haversine_m
from models.network.planning import RoutePlanner
from models.network.roads import RoadNetwork


@dataclass(frozen=True)
class Stop:
    """Standing still for ``minutes``; ``wander_m`` > 0: in a car park that far off the road."""

    minutes: float
    wander_m: float = 0.0


@dataclass(frozen=True)
class Detour:
    """``fixes`` seconds off the map, out to ``reach_m`` from the road and back."""

    fixes: int
    reach_m: float = 150.0


#: the parked phone's drift: AR(1) coefficient and innovation per second (stationary spread ~8 m)
DRIFT_AR, DRIFT_STEP_M = 0.97, 2.0
#: multipath: chance per second that a jump starts, its length (s) and its distance (m)
JUMP_RATE, JUMP_SECONDS, JUMP_M = 0.03, (1, 8), (20.0, 80.0)


def drives_without_u_turns(
    network: RoadNetwork, n: int, rng: np.random.Generator, *, min_distance_m: float = 2500.0
) -> list[NDArray[np.int64]]:
    """Up to ``n`` fastest segment paths between random places at least ``min_distance_m`` apart, none turning
    back on itself (at 1 Hz a U-turn's fixes out and back lie on each other: which carriageway a fix is on is a
    guess, with or without a stop)."""
    planner = RoutePlanner(network, travel_time_s(network)[network.turn_targets])
    start, end = network.segment_start_node, network.segment_end_node
    out: list[NDArray[np.int64]] = []
    for origin, goal in sample_od_pairs(network, 4 * n, rng, min_distance_m=min_distance_m):
        path = planner.route(int(origin), int(goal)).segments
        if not np.any((start[path[1:]] == end[path[:-1]]) & (end[path[1:]] == start[path[:-1]])):
            out.append(path)
            if len(out) == n:
                break
    return out


def _parked_gps(n: int, rng: np.random.Generator) -> NDArray[np.float64]:
    """(n, 2) metres: the drift and multipath jumps of a phone that does not move."""
    drift = np.zeros((n, 2))
    for k in range(1, n):
        drift[k] = DRIFT_AR * drift[k - 1] + rng.normal(0.0, DRIFT_STEP_M, 2)
    k = 0
    while k < n:
        if rng.random() < JUMP_RATE:
            length = int(rng.integers(JUMP_SECONDS[0], JUMP_SECONDS[1] + 1))
            angle, distance = rng.uniform(0.0, 2.0 * np.pi), rng.uniform(*JUMP_M)
            drift[k : k + length] += distance * np.array([np.cos(angle), np.sin(angle)])
            k += length
        k += 1
    return drift


def _excursion(n: int, reach_m: float, wander_m: float, rng: np.random.Generator) -> NDArray[np.float64]:
    """(n,) metres off the road, perpendicular, and (n,) along it: out to ``reach_m`` at a walking pace, around a
    ``wander_m`` circle there, back; stacked as (n, 2) [across, along]."""
    out = max(2, min(n // 3, int(reach_m / 5.0)))  # 5 m/s off the road
    across = np.full(n, reach_m)
    across[:out] = np.linspace(0.0, reach_m, out)
    across[n - out :] = np.linspace(reach_m, 0.0, out)
    along = np.zeros(n)
    if wander_m > 0.0 and n > 2 * out:
        phase = np.linspace(0.0, 2.0 * np.pi * max(1.0, (n - 2 * out) / 120.0), n - 2 * out)
        across[out : n - out] += 0.5 * wander_m * np.sin(phase)
        along[out : n - out] = 0.5 * wander_m * (1.0 - np.cos(phase)) * rng.choice([-1.0, 1.0])
    return np.column_stack([across, along])


def drive_with_stops(
    network: RoadNetwork,
    path: NDArray[np.int64],
    rng: np.random.Generator,
    *,
    stops: tuple[Stop, ...] = (),
    detours: tuple[Detour, ...] = (),
    speed_mps: float = 10.0,
    sigma_m: float = 4.0,
) -> NDArray[np.float64]:
    """(n, 3) [lon, lat, t] fixes, one a second, of a drive along ``path`` (k,) from the middle of its first
    segment to the middle of its last, with ``stops`` and then ``detours`` spread evenly along it (each at least
    60 m from the drive's ends and from the next)."""
    line = network.path_points(path)
    lat0 = float(np.radians(line[0, 1]))
    x = np.radians(line[:, 0] - line[0, 0]) * EARTH_RADIUS_M * np.cos(lat0)
    y = np.radians(line[:, 1] - line[0, 1]) * EARTH_RADIUS_M
    step = haversine_m(line[:-1, 0], line[:-1, 1], line[1:, 0], line[1:, 1])
    distance = np.concatenate([[0.0], np.cumsum(step)])
    begin = 0.5 * float(network.length_m[path[0]])
    end = distance[-1] - 0.5 * float(network.length_m[path[-1]])
    events: list[Stop | Detour] = [*stops, *detours]
    at = begin + (end - begin) * (np.arange(1, len(events) + 1) / (len(events) + 1))
    if end - begin < 60.0 * (len(events) + 1):
        raise ValueError(f"a drive of {end - begin:.0f} m is too short for {len(events)} stops and detours")
    along_parts: list[NDArray[np.float64]] = []
    offset_parts: list[NDArray[np.float64]] = []  # (n, 2) [across, along] off the road, metres
    parked_parts: list[NDArray[np.bool_]] = []
    last = begin
    for where, event in zip(at, events, strict=True):
        moving = np.arange(last, where, speed_mps)
        along_parts.append(moving)
        offset_parts.append(np.zeros((moving.shape[0], 2)))
        parked_parts.append(np.zeros(moving.shape[0], dtype=bool))
        if isinstance(event, Stop):
            n = max(1, round(event.minutes * 60.0))
            away = _excursion(n, event.wander_m, 30.0, rng) if event.wander_m > 0.0 else np.zeros((n, 2))
        else:
            n = event.fixes
            away = _excursion(n, event.reach_m, 0.0, rng)
        along_parts.append(np.full(n, where))
        offset_parts.append(away)
        parked_parts.append(np.full(n, isinstance(event, Stop)))
        last = where
    tail = np.arange(last, end, speed_mps)
    along = np.concatenate([*along_parts, tail, [end]])
    offset = np.concatenate([*offset_parts, np.zeros((tail.shape[0] + 1, 2))])
    parked = np.concatenate([*parked_parts, np.zeros(tail.shape[0] + 1, dtype=bool)])
    # Where on the line, and its direction there (the excursions go off to its left).
    px, py = np.interp(along, distance, x), np.interp(along, distance, y)
    piece = np.clip(np.searchsorted(distance, along, side="right") - 1, 0, len(step) - 1)
    dx, dy = x[piece + 1] - x[piece], y[piece + 1] - y[piece]
    norm = np.maximum(np.hypot(dx, dy), 1e-9)
    ux, uy = dx / norm, dy / norm
    px = px + offset[:, 1] * ux - offset[:, 0] * uy
    py = py + offset[:, 1] * uy + offset[:, 0] * ux
    noise = rng.normal(0.0, sigma_m, (along.shape[0], 2))
    if parked.any():
        noise[parked] += _parked_gps(int(parked.sum()), rng)
    px, py = px + noise[:, 0], py + noise[:, 1]
    lat = line[0, 1] + np.degrees(py / EARTH_RADIUS_M)
    lon = line[0, 0] + np.degrees(px / (EARTH_RADIUS_M * np.cos(lat0)))
    return np.column_stack([lon, lat, np.arange(along.shape[0], dtype=np.float64)])
