"""Reward weights in words a person reads: each feature's cost as seconds of driving ("avoids left turns:
40 s each").

A path's probability is ∝ exp(θ·f) (seed Eq. 6), so a driver trades one unit of feature k against
θ_k / θ_time_min minutes of driving: with θ_time_min < 0 (time is a cost), 60 θ_k / θ_time_min is how many
seconds of driving one unit of k costs them (negative: they would drive that much longer to get one). Road-class
and lane features are per km against local streets, turns against going straight (``models.network.features``)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from models.network.features import CLASS_GROUPS

#: what one unit of each feature is, and how a unit is named in "N s <per>"
_UNITS: dict[str, tuple[str, str]] = {
    "length_km": ("distance", "per km"),
    "time_min": ("driving time", "per minute"),
    "km_lanes_2": ("two-lane roads", "per km"),
    "km_lanes_3plus": ("roads of three or more lanes", "per km"),
    "km_speed_le30": ("roads of 30 km/h or less", "per km"),
    "km_speed_51_80": ("roads of 51–80 km/h", "per km"),
    "km_speed_gt80": ("roads faster than 80 km/h", "per km"),
    "turn_slight": ("slight turns", "each"),
    "turn_left": ("left turns", "each"),
    "turn_right": ("right turns", "each"),
    "turn_sharp_left": ("sharp left turns", "each"),
    "turn_sharp_right": ("sharp right turns", "each"),
    "turn_u": ("U-turns", "each"),
    "signals": ("traffic signals", "each"),
    "stop": ("stop signs", "each"),
    "give_way": ("give-way signs", "each"),
    "constant": ("junctions (every decision)", "each"),
}
_CLASS_WORDS = {"km_link": "slip roads", "km_living_street": "living streets", "km_service": "service roads"}
#: below this many seconds per unit a weight is read as indifference
INDIFFERENT_S = 0.5


def describe(feature: str) -> tuple[str, str]:
    """(what a unit of ``feature`` is, its "per" phrase); an unknown feature is named as it is."""
    if feature in _UNITS:
        return _UNITS[feature]
    if feature in CLASS_GROUPS:
        return (_CLASS_WORDS.get(feature, f"{feature.removeprefix('km_')} roads"), "per km")
    return (feature, "per unit")


@dataclass(frozen=True)
class Explained:
    feature: str
    what: str
    theta: float
    seconds: float | None  # cost of one unit as seconds of driving; None without a time cost
    words: str


def explain(names: Sequence[str], theta: Sequence[float]) -> list[Explained]:
    """Each weight as seconds of driving per unit, in words. Time itself is the unit; without a negative
    ``time_min`` weight (time not a cost) weights are given as they are (log-probability per unit)."""
    weights = dict(zip(names, (float(v) for v in theta), strict=True))
    per_minute = weights.get("time_min", 0.0)
    out = []
    for name, value in weights.items():
        what, per = describe(name)
        if per_minute >= 0.0:
            seconds = None
            words = f"{what}: weight {value:+.2f} {per}"
        elif name == "time_min":
            seconds = 60.0
            words = "driving time: the unit (60 s per minute)"
        else:
            seconds = 60.0 * value / per_minute  # both negative for a cost: avoided
            if abs(seconds) < INDIFFERENT_S:
                words = f"indifferent to {what}"
            elif seconds > 0:
                words = f"avoids {what}: {seconds:.0f} s {per}"
            else:
                words = f"prefers {what}: {-seconds:.0f} s {per}"
        out.append(Explained(name, what, value, None if seconds is None else round(seconds, 1), words))
    return out
