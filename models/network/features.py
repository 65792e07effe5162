"""Turn features: one row per turn, describing what a driver takes on by making that turn.

Row ``j`` of the matrix describes turn ``j`` (``network.turn_targets[j]``): the segment it enters and the
manoeuvre at the junction. A path's feature count f_ζ is the sum of the rows of its turns (seed Eq. 6); the
first segment of a path is shared by every path from that origin, so it carries no row.

Features (``FEATURE_NAMES``, stable; ``FEATURE_SET_VERSION`` changes whenever their meaning does):

``length_km``, ``time_min``
    Length of the entered segment and its free-flow travel time (posted speed, else ``DEFAULT_SPEED_KMH``).
``km_motorway`` … ``km_service``
    One-hot road class group of the entered segment, scaled by its length in km, so that a weight is a cost
    per km on that class (as in PROCAB). Local streets (residential, unclassified, road) are the reference
    group and have no column; their cost is carried by ``length_km``. This keeps features linearly
    independent, so weights are identifiable.
``km_lanes_2``, ``km_lanes_3plus``
    Lanes in the driving direction (one lane is the reference), in km.
``km_speed_le30``, ``km_speed_51_80``, ``km_speed_gt80``
    Free-flow speed band in km/h (31–50 is the reference), in km.
``turn_slight``, ``turn_left``, ``turn_right``, ``turn_sharp_left``, ``turn_sharp_right``, ``turn_u``
    Turn type by heading change (straight is the reference). Left/right are named for right-hand traffic: in a
    left-hand-traffic network they are mirrored, so ``turn_left`` is always the turn across oncoming traffic
    and a learned weight means the same manoeuvre in every country.
``signals``, ``stop``, ``give_way``
    The junction where the turn is made is controlled by traffic signals / a stop sign / a give-way sign
    for traffic arriving on the segment being left.
``constant``
    1 for every turn: a per-decision cost.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.network.roads import (
    CONTROL_GIVE_WAY,
    CONTROL_SIGNALS,
    CONTROL_STOP,
    ROAD_CLASSES,
    RoadNetwork,
)

FEATURE_SET_VERSION = 1

#: Free-flow speed (km/h) by class where no usable ``maxspeed`` is known (urban European defaults).
DEFAULT_SPEED_KMH: dict[str, float] = {
    "motorway": 110.0,
    "motorway_link": 60.0,
    "trunk": 90.0,
    "trunk_link": 50.0,
    "primary": 60.0,
    "primary_link": 40.0,
    "secondary": 50.0,
    "secondary_link": 40.0,
    "tertiary": 50.0,
    "tertiary_link": 30.0,
    "unclassified": 40.0,
    "residential": 40.0,
    "living_street": 10.0,
    "service": 20.0,
    "road": 40.0,
}
#: Lanes per direction by class where the data has none.
DEFAULT_LANES: dict[str, int] = {"motorway": 2, "trunk": 2, "primary": 2}
SPEED_LIMITS_KMH = (5.0, 150.0)  # free-flow speeds are clipped to this range

CLASS_GROUPS: dict[str, tuple[str, ...]] = {
    "km_motorway": ("motorway",),
    "km_trunk": ("trunk",),
    "km_primary": ("primary",),
    "km_secondary": ("secondary",),
    "km_tertiary": ("tertiary",),
    "km_link": ("motorway_link", "trunk_link", "primary_link", "secondary_link", "tertiary_link"),
    "km_living_street": ("living_street",),
    "km_service": ("service",),
}
TURN_TYPES = ("turn_slight", "turn_left", "turn_right", "turn_sharp_left", "turn_sharp_right", "turn_u")
#: Upper bounds (degrees of heading change) of straight, slight and normal turns; beyond is sharp.
STRAIGHT_MAX_DEG = 25.0
SLIGHT_MAX_DEG = 60.0
TURN_MAX_DEG = 120.0

FEATURE_NAMES: tuple[str, ...] = (
    "length_km",
    "time_min",
    *CLASS_GROUPS,
    "km_lanes_2",
    "km_lanes_3plus",
    "km_speed_le30",
    "km_speed_51_80",
    "km_speed_gt80",
    *TURN_TYPES,
    "signals",
    "stop",
    "give_way",
    "constant",
)

#: The features that grow with the length of the entered segment (the rest belong to the junction).
PER_LENGTH: tuple[str, ...] = tuple(
    name for name in FEATURE_NAMES if name in ("length_km", "time_min") or name.startswith("km_")
)

_MPH = 1.609344
_KNOT = 1.852
#: Implicit speed zones (``CC:zone`` values), km/h; per-country entries override the generic ones.
_ZONE_SPEEDS: dict[str, float] = {
    "urban": 50.0,
    "rural": 90.0,
    "trunk": 100.0,
    "motorway": 120.0,
    "living_street": 20.0,
    "walk": 7.0,
    "bicycle_road": 30.0,
    "school": 30.0,
}
_COUNTRY_ZONE_SPEEDS: dict[str, dict[str, float]] = {
    "GB": {
        "urban": 30 * _MPH,
        "rural": 60 * _MPH,
        "nsl_single": 60 * _MPH,
        "nsl_dual": 70 * _MPH,
        "motorway": 70 * _MPH,
    },
    "DE": {"rural": 100.0, "motorway": 130.0},
    "FR": {"rural": 80.0, "motorway": 130.0},
    "IT": {"motorway": 130.0},
    "AT": {"rural": 100.0, "motorway": 130.0},
}
_NUMBER_UNIT = re.compile(r"^\s*(\d+(?:[.,]\d+)?)\s*(km/h|kmh|kph|mph|knots)?\s*$")
_ZONE_NUMBER = re.compile(r"^([a-z]{2}):zone:?(\d+)$")


def parse_maxspeed(value: str | None) -> float:
    """A posted speed in km/h from an OSM ``maxspeed`` value, or NaN when it gives no number.

    Understands ``"50"``, ``"50 km/h"``, ``"30 mph"``, ``"10 knots"``, ``"walk"``, zone values such as
    ``"PT:urban"``, ``"DE:zone30"`` / ``"DE:zone:30"``, and lists (``"50;30"``: the first). ``"none"``,
    ``"signals"`` and ``"variable"`` give NaN (no fixed limit: the class default applies).
    """
    if value is None:
        return math.nan
    text = value.strip().lower()
    if ";" in text:
        text = text.split(";", 1)[0].strip()
    if not text:
        return math.nan
    match = _NUMBER_UNIT.match(text)
    if match:
        number = float(match.group(1).replace(",", "."))
        unit = match.group(2)
        if unit == "mph":
            number *= _MPH
        elif unit == "knots":
            number *= _KNOT
        return number if number > 0 else math.nan
    if text == "walk":
        return _ZONE_SPEEDS["walk"]
    zone_number = _ZONE_NUMBER.match(text)
    if zone_number:
        return float(zone_number.group(2))
    if ":" in text:
        country, zone = text.split(":", 1)
        speed = _COUNTRY_ZONE_SPEEDS.get(country.upper(), {}).get(zone, _ZONE_SPEEDS.get(zone))
        if speed is not None:
            return float(speed)
    return math.nan


def free_flow_speed_kmh(network: RoadNetwork) -> NDArray[np.float64]:
    """(m,) free-flow speed of each segment: its posted speed, else the class default, clipped."""
    defaults = np.array([DEFAULT_SPEED_KMH[name] for name in ROAD_CLASSES])
    speed = np.where(np.isnan(network.maxspeed_kmh), defaults[network.road_class], network.maxspeed_kmh)
    return np.clip(speed, *SPEED_LIMITS_KMH)


def travel_time_s(network: RoadNetwork) -> NDArray[np.float64]:
    """(m,) free-flow travel time of each segment in seconds."""
    return network.length_m / (free_flow_speed_kmh(network) / 3.6)


def effective_lanes(network: RoadNetwork) -> NDArray[np.int8]:
    """(m,) lanes in the driving direction, with class defaults where unknown."""
    defaults = np.array([DEFAULT_LANES.get(name, 1) for name in ROAD_CLASSES], dtype=np.int8)
    return np.where(network.lanes > 0, network.lanes, defaults[network.road_class]).astype(np.int8)


def turn_type_columns(network: RoadNetwork) -> NDArray[np.float64]:
    """(k, len(TURN_TYPES)) one-hot turn type per turn (all zero for straight on)."""
    angle = network.turn_angles
    if network.driving_side == "left":
        angle = -angle  # mirror, so "left" is the turn across oncoming traffic
    magnitude = np.abs(angle)
    is_u = network.turn_is_u
    left = angle > 0
    slight = (magnitude >= STRAIGHT_MAX_DEG) & (magnitude < SLIGHT_MAX_DEG)
    normal = (magnitude >= SLIGHT_MAX_DEG) & (magnitude < TURN_MAX_DEG)
    sharp = magnitude >= TURN_MAX_DEG
    columns = np.stack(
        [slight, normal & left, normal & ~left, sharp & left, sharp & ~left, np.zeros_like(slight)], axis=1
    )
    columns[is_u] = False
    columns[is_u, TURN_TYPES.index("turn_u")] = True
    return columns.astype(np.float64)


@dataclass(frozen=True, eq=False)
class TurnFeatures:
    """The feature matrix of a network: ``values`` (n_turns, n_features), columns named by ``names``."""

    names: tuple[str, ...]
    values: NDArray[np.float64]
    version: int = FEATURE_SET_VERSION

    def __post_init__(self) -> None:
        if self.values.ndim != 2 or self.values.shape[1] != len(self.names):
            raise ValueError(f"values must have shape (n_turns, {len(self.names)}), got {self.values.shape}")
        self.values.setflags(write=False)

    def column(self, name: str) -> NDArray[np.float64]:
        """(n_turns,) one feature."""
        return self.values[:, self.names.index(name)]


def turn_features(network: RoadNetwork) -> TurnFeatures:
    """The (n_turns, n_features) feature matrix of ``network``, columns in ``FEATURE_NAMES`` order."""
    entered = network.turn_targets
    left_behind = network.turn_sources
    km = network.length_m[entered] / 1000.0
    speed = free_flow_speed_kmh(network)[entered]
    road_class = network.road_class[entered]
    lanes = effective_lanes(network)[entered]
    control = network.end_control[left_behind]

    columns: dict[str, NDArray[np.float64]] = {
        "length_km": km,
        "time_min": km / speed * 60.0,
    }
    for name, members in CLASS_GROUPS.items():
        codes = [ROAD_CLASSES.index(member) for member in members]
        columns[name] = km * np.isin(road_class, codes)
    columns["km_lanes_2"] = km * (lanes == 2)
    columns["km_lanes_3plus"] = km * (lanes >= 3)
    columns["km_speed_le30"] = km * (speed <= 30.0)
    columns["km_speed_51_80"] = km * ((speed > 50.0) & (speed <= 80.0))
    columns["km_speed_gt80"] = km * (speed > 80.0)
    turn_types = turn_type_columns(network)
    for i, name in enumerate(TURN_TYPES):
        columns[name] = turn_types[:, i]
    columns["signals"] = ((control & CONTROL_SIGNALS) > 0).astype(np.float64)
    columns["stop"] = ((control & CONTROL_STOP) > 0).astype(np.float64)
    columns["give_way"] = ((control & CONTROL_GIVE_WAY) > 0).astype(np.float64)
    columns["constant"] = np.ones(network.n_turns)

    values = np.empty((network.n_turns, len(FEATURE_NAMES)), dtype=np.float64)
    for i, name in enumerate(FEATURE_NAMES):
        values[:, i] = columns[name]
    return TurnFeatures(names=FEATURE_NAMES, values=values)
