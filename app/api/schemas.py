"""Request and response bodies of the v1 API ([lon, lat], metres, seconds, epoch-second times)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, model_validator

from app.api.geometry import significant
from app.services.destinations import EndingChance, NextTurns
from app.services.times import Duration
from models.matching.hmm import Break, BreakReason
from models.maxent.destinations import Place


def _json_integer(value: Any) -> Any:
    """An integer as JSON Schema means one: 12 or 12.0, never true, "12" or 12.5."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError("should be an integer")
    if isinstance(value, float):
        if not value.is_integer():
            raise ValueError("should be an integer")
        return int(value)
    return value


JsonInt = Annotated[int, BeforeValidator(_json_integer)]

# Numbers and flags are strict: JSON false is no time and 0 no flag (pydantic would otherwise coerce them).
Longitude = Annotated[float, Field(ge=-180.0, le=180.0, allow_inf_nan=False, strict=True)]
Latitude = Annotated[float, Field(ge=-90.0, le=90.0, allow_inf_nan=False, strict=True)]
EpochSeconds = Annotated[float, Field(ge=0.0, le=1e11, allow_inf_nan=False, strict=True)]
#: no NUL character (PostgreSQL cannot store one; the server refuses any request holding one)
NO_NUL = r"^[^\x00]*$"
NETWORK_NAME = r"^[A-Za-z0-9][A-Za-z0-9_.-]*$"
#: a query coordinate: LON,LAT in degrees
COORDINATE = r"^\s*[-+]?(\d+(\.\d*)?|\.\d+)([eE][-+]?\d+)?\s*,\s*[-+]?(\d+(\.\d*)?|\.\d+)([eE][-+]?\d+)?\s*$"
#: what each pattern asks for, in words (validation errors say this instead of the regular expression)
PATTERN_WORDS = {
    NO_NUL: "must not contain NUL characters",
    NETWORK_NAME: "a network name: a letter or digit, then letters, digits, '_', '.' or '-'",
    COORDINATE: "expected LON,LAT in degrees, e.g. -8.6109,41.1496 (one point: use separate parameters for others)",
}
UserId = Annotated[str, Field(min_length=1, max_length=200, pattern=NO_NUL)]
NetworkName = Annotated[str, Field(min_length=1, max_length=100, pattern=NETWORK_NAME)]
AttributeName = Annotated[str, Field(min_length=1, max_length=200, pattern=NO_NUL)]

#: the most points one request may carry
MAX_POINTS = 10_000
#: a map-matching request may be far longer (matched in bounded memory: ``MatcherConfig.settle_after``)
MAX_MATCH_POINTS = 200_000
MAX_LIVE_POINTS = 1_000


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _times_do_not_decrease(times: list[float]) -> None:
    for i in range(1, len(times)):
        if times[i] < times[i - 1]:
            raise ValueError(f"times must not decrease (point {i} is earlier than point {i - 1})")


def _ordered_points(points: list[tuple[float, float, float]]) -> list[tuple[float, float, float]]:
    _times_do_not_decrease([p[2] for p in points])
    return points


class PointObject(Strict):
    """A point as an object, as live trips send them (``seq`` is accepted and not needed here)."""

    lon: Longitude
    lat: Latitude
    t: EpochSeconds
    seq: Annotated[int, Field(ge=0, le=10_000_000), BeforeValidator(_json_integer)] | None = None


def _as_arrays(points: list[Any]) -> list[tuple[float, float, float]]:
    return [(p.lon, p.lat, p.t) if isinstance(p, PointObject) else p for p in points]


#: [[lon, lat, t], …] or [{lon, lat, t}, …] (the live trips' shape), with times that do not decrease
TimedPoints = Annotated[
    list[tuple[Longitude, Latitude, EpochSeconds] | PointObject],
    AfterValidator(_as_arrays),
    AfterValidator(_ordered_points),
]


class WeightsUsed(BaseModel):
    id: int
    scope: Literal["user", "attribute", "group", "population"] = Field(
        description="whose weights these are: the user's own, their attribute combination's, group's or everyone's"
    )
    key: str = Field(description="the user id, attribute combination or group they belong to ('' for population)")
    fallback: Literal["unknown_user", "not_trained"] | None = Field(
        default=None,
        description="set when the requested user_id is not served weights of their own: unknown_user — no such "
        "user in the database (a typo? served the default group's or everyone's weights); not_trained — the user "
        "is known but no training has learned their weights yet. Null when their own served (or no user asked).",
    )


class Waypoint(BaseModel):
    location: tuple[float, float] = Field(description="the point on the road the route starts or ends at")
    segment_id: int
    distance_m: float = Field(description="from the requested coordinate to that point")


class RouteOut(BaseModel):
    geometry: Any = Field(description="GeoJSON LineString, or a polyline6 string")
    distance_m: float
    duration_s: float = Field(description="expected duration: learned travel times when the network has them")
    duration_interval_s: tuple[float, float] | None = Field(
        default=None, description="10–90 % interval of the duration (learned travel times only)"
    )
    probability: float | None = Field(
        description="P(route | origin, destination) under the served weights (null before any training)"
    )
    segments: list[int]


class DurationsUsed(BaseModel):
    source: Literal["learned", "posted"] = Field(
        description="learned: the network's active travel times (procab speeds build); posted: posted speeds"
    )
    travel_times_id: int | None = None
    band: str | None = Field(default=None, description="the time band of the departure, e.g. 'weekday morning'")
    depart_at: int = Field(description="departure time used, epoch seconds")


class RoutesOut(BaseModel):
    routes: list[RouteOut] = Field(description="the profile's best route first, then its alternatives")
    waypoints: list[Waypoint]
    weights: WeightsUsed | None = Field(
        description="the weights that priced the routes (null for fastest/shortest before any training)"
    )
    durations: DurationsUsed


class PredictIn(Strict):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"user_id": "u1", "points": [[-8.61, 41.15, 1782900000], [-8.611, 41.151, 1782900015]], "k": 5}
            ]
        },
    )

    user_id: UserId
    network: NetworkName | None = None
    points: TimedPoints = Field(min_length=2, max_length=MAX_POINTS)
    k: JsonInt = Field(default=5, ge=1, le=50)


BEST_GUESS = Field(
    default=None,
    description="the single point (lon, lat) to give when one point is scored by its distance to where the trip"
    " ends: the posterior's geometric median (the point that minimises the expected distance), pulled toward the"
    " car by the chance that the trip ends soon (``ending_soon``); it hedges between the places, and early in a"
    " trip it is closer on average than the top place",
)


class EndingSoonOut(BaseModel):
    within_m: float = Field(description="the stretch of driving ahead the chance is about (m)")
    probability: float = Field(
        description="the chance that the trip ends within that stretch, from how far it has driven (learned from"
        " the training trips); the best guess is pulled this share of the way toward the car"
    )


class NextTurnOut(BaseModel):
    segment_id: int
    location: tuple[float, float] = Field(description="the midpoint (lon, lat) of the segment the turn leads to")
    probability: float


class NextTurnsOut(BaseModel):
    turns: list[NextTurnOut] = Field(description="the ways on from the car's segment, most likely first")
    ends_here: float = Field(description="the chance that the trip ends on the car's segment instead")


NEXT_TURNS = Field(
    default=None,
    description="the next turn at the car's segment, marginal over where the trip may be going (absent before"
    " training)",
)
ENDING_SOON = Field(default=None, description="how likely the trip is to end soon (absent before training)")


class DestinationOut(BaseModel):
    location: tuple[float, float]
    probability: float
    segment_id: int
    remaining_s: float | None = Field(
        default=None, description="expected time to get there from the last point (learned times, trip's pace)"
    )
    remaining_interval_s: tuple[float, float] | None = Field(default=None, description="10–90 % interval")
    arrival_at: float | None = Field(default=None, description="the last point's time + remaining_s (epoch s)")


class MatchBreak(BaseModel):
    after_point: int = Field(description="index of the last point of the piece before the break")
    before_point: int = Field(description="index of the first point of the piece after it")
    reason: BreakReason = Field(
        description="off_map: points between were too far from any road; too_fast: the jump between the two "
        "points is faster than any car; no_route: no road connects them within the search bound"
    )


class MatchedOut(BaseModel):
    segments: list[int] = Field(
        description="the matched segment path: the longest piece (predictions) or the piece since the last break "
        "(live trips)"
    )
    current_segment: int | None
    breaks: list[MatchBreak] = Field(default_factory=list, description="where the trace broke into pieces, and why")


class PredictOut(BaseModel):
    destinations: list[DestinationOut]
    best_guess: tuple[float, float] | None = BEST_GUESS
    ending_soon: EndingSoonOut | None = ENDING_SOON
    next_turns: NextTurnsOut | None = NEXT_TURNS
    matched: MatchedOut
    weights: WeightsUsed


class TripIn(Strict):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"user_id": "u1"}]})

    user_id: UserId
    network: NetworkName | None = None


class TripCreated(BaseModel):
    trip_id: str


class LivePointIn(Strict):
    seq: JsonInt = Field(ge=0, le=10_000_000)
    lon: Longitude
    lat: Latitude
    t: EpochSeconds


class LivePointsIn(Strict):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"points": [{"seq": 0, "lon": -8.61, "lat": 41.15, "t": 1782900000}], "k": 5}]},
    )

    points: list[LivePointIn] = Field(min_length=1, max_length=MAX_LIVE_POINTS)
    k: JsonInt = Field(default=5, ge=1, le=50)

    @model_validator(mode="after")
    def _ordered(self) -> LivePointsIn:
        ordered = sorted(self.points, key=lambda p: p.seq)
        _times_do_not_decrease([p.t for p in ordered])
        return self


class RemainingRoute(BaseModel):
    segments: list[int]
    geometry: Any
    distance_m: float
    duration_s: float


class TripState(BaseModel):
    trip_id: str
    user_id: str
    network: str
    status: Literal["active", "ended"]
    points: int
    accepted: int = 0
    ignored: int = Field(default=0, description="points whose seq was already stored (retries)")
    matched: MatchedOut
    destinations: list[DestinationOut]
    best_guess: tuple[float, float] | None = BEST_GUESS
    ending_soon: EndingSoonOut | None = ENDING_SOON
    next_turns: NextTurnsOut | None = NEXT_TURNS
    route: RemainingRoute | None = Field(description="the most likely remaining route to the top destination")
    weights: WeightsUsed
    stored_trip_id: int | None = None
    stored_trip: StoredTripOut | None = Field(
        default=None,
        description="once ended: the trip stored for training (its matched path is in matched; GET "
        "/v1/users/{user_id}/trips/{trip_id} replays it); null while active, with keep false, or when its points "
        "matched fewer than two segments",
    )


class TripEndIn(Strict):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"keep": True}]})

    keep: bool = Field(default=True, description="store the trip for training", strict=True)


class MatchIn(Strict):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"points": [[-8.61, 41.15, 1782900000], [-8.611, 41.151, 1782900015]]}]},
    )

    network: NetworkName | None = None
    points: TimedPoints = Field(min_length=1, max_length=MAX_MATCH_POINTS)


class MatchedPoint(BaseModel):
    location: tuple[float, float]
    segment_id: int
    distance_m: float


class MatchPiece(BaseModel):
    segments: list[int]
    geometry: Any
    first_point: int = Field(description="index of the piece's first matched point")
    last_point: int = Field(description="index of its last matched point")
    distance_m: float


class MatchOut(BaseModel):
    segments: list[int] = Field(description="the longest piece's segment path (every piece is in pieces)")
    geometry: Any = Field(description="the longest piece's geometry")
    pieces: list[MatchPiece] = Field(description="every connected piece of the match, in trace order")
    points: list[MatchedPoint | None] = Field(description="per input point; null where it was skipped")
    matched_share: float
    breaks: int = Field(description="how many times the trace broke (pieces − 1)")
    break_points: list[MatchBreak] = Field(description="where each break is, and why")


class RetrainIn(Strict):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"scope": "all"}]})

    scope: Literal["all", "users"] = "all"
    network: NetworkName | None = None
    users: list[UserId] = Field(default_factory=list, max_length=10_000)
    # The bounds before the validator, so that the schema states them as minimum/maximum.
    types: Annotated[int, Field(ge=0, le=20), BeforeValidator(_json_integer)] | Literal["auto"] = Field(
        default=0, description="latent driver types by EM (scope all): K types, 0 for none, or auto (K by BIC)"
    )
    attributes: list[AttributeName] = Field(
        default_factory=list,
        max_length=20,
        description="users' attribute columns to learn preferences from (scope all; models.maxent.attributes)",
    )
    attribute_features: list[AttributeName] = Field(
        default_factory=list, max_length=64, description="road features the attributes act on (default: a chosen set)"
    )

    @model_validator(mode="after")
    def _users_for_users_scope(self) -> RetrainIn:
        if self.scope == "users" and not self.users:
            raise ValueError("scope 'users' needs a non-empty users list")
        return self


class JobCreated(BaseModel):
    job_id: int
    status: str


class JobOut(BaseModel):
    id: int
    network: str
    scope: str
    status: str
    progress: float
    stage: str
    error: str | None
    result: dict[str, Any]
    created_at: float
    started_at: float | None
    finished_at: float | None


class JobsOut(BaseModel):
    jobs: list[JobOut] = Field(description="newest first")
    next_offset: int | None = Field(description="pass as offset for the next page; null on the last")


class WeightsOut(BaseModel):
    id: int
    network: str
    scope: str
    key: str
    active: bool
    job_id: int | None
    created_at: float
    metrics: dict[str, Any]
    theta: dict[str, float]


#: the longest an incident may last (a closure for roadworks of a season; renew it after)
MAX_INCIDENT_S = 366 * 86400
#: a polygon ring: [[lon, lat], …], at least a triangle
PolygonRing = Annotated[list[tuple[Longitude, Latitude]], Field(min_length=3, max_length=10_000)]


class SegmentsArea(Strict):
    # The bounds before the validator, so that the schema states them as minimum/maximum.
    segments: list[Annotated[int, Field(ge=0, le=2**31 - 1), BeforeValidator(_json_integer)]] = Field(
        min_length=1, max_length=100_000, description="the segments it affects"
    )


class PolygonArea(Strict):
    polygon: PolygonRing = Field(description="[[lon, lat], …]: every segment whose midpoint lies inside")


class _IncidentBody(Strict):
    network: NetworkName | None = None
    where: SegmentsArea | PolygonArea = Field(description="{segments: [...]} or {polygon: [[lon, lat], ...]}")
    starts_at: EpochSeconds | None = Field(default=None, description="default: now")
    ends_at: EpochSeconds = Field(description="when it expires by itself (epoch s)")
    description: Annotated[str, Field(max_length=500, pattern=NO_NUL)] = ""


class ClosureIn(_IncidentBody):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"kind": "closed", "where": {"segments": [12, 13]}, "ends_at": 1782990000}]},
    )

    kind: Literal["closed"]


class SlowdownIn(_IncidentBody):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "kind": "slow",
                    "factor": 2.0,
                    "where": {"polygon": [[-8.62, 41.14], [-8.60, 41.14], [-8.61, 41.16]]},
                    "ends_at": 1782990000,
                }
            ]
        },
    )

    kind: Literal["slow"]
    factor: Annotated[float, Field(gt=1.0, le=100.0, allow_inf_nan=False)] = Field(description="travel times × factor")


IncidentIn = Annotated[ClosureIn | SlowdownIn, Field(discriminator="kind")]


class IncidentOut(BaseModel):
    id: int
    network: str
    kind: Literal["closed", "slow"]
    factor: float
    segments: list[int]
    starts_at: float
    ends_at: float
    active: bool = Field(description="in force now")
    description: str
    created_at: float


class IncidentsOut(BaseModel):
    incidents: list[IncidentOut]
    next_offset: int | None = Field(description="pass as offset for the next page; null on the last")


class NetworkOut(BaseModel):
    name: str
    version: str
    segments: int
    bbox: tuple[float, float, float, float] = Field(description="west, south, east, north")
    trained: bool = Field(description="whether any weights are active (personalised routes and predictions)")
    feature_names: list[str]


class NetworksOut(BaseModel):
    networks: list[NetworkOut]


class UserOut(BaseModel):
    user_id: str
    group: str
    trips: int = Field(description="stored trips (all networks)")


class UsersOut(BaseModel):
    users: list[UserOut]
    next_offset: int | None = Field(description="pass as offset for the next page; null on the last")


class StoredTripOut(BaseModel):
    trip_id: int
    network: str
    external_id: str
    source: str
    started_at: float | None
    points: int
    distance_m: float = Field(description="length of the matched path")


class StoredTripsOut(BaseModel):
    trips: list[StoredTripOut] = Field(description="newest first")
    next_offset: int | None = Field(description="pass as offset for the next page; null on the last")


class StoredTripDetail(StoredTripOut):
    coordinates: list[tuple[float, float, float | None]] = Field(description="[lon, lat, t] as recorded")
    segments: list[int] = Field(description="the matched path (its longest piece)")
    geometry: Any = Field(description="the matched path as a GeoJSON LineString")


class FeatureWeight(BaseModel):
    feature: str
    what: str = Field(description="what the feature counts, in words")
    theta: float = Field(description="the served weight (reward per unit; negative: a cost)")
    population_theta: float
    seconds: float | None = Field(
        description="the cost per unit as seconds of driving (60 θ / θ_time_min); null without a time weight"
    )
    population_seconds: float | None
    words: str = Field(description="e.g. 'avoids left turns: 40 s each'")


class WeightsExplainedOut(BaseModel):
    user_id: str
    network: str
    weights: WeightsUsed
    population_id: int
    features: list[FeatureWeight]


class DriverTypeOut(BaseModel):
    type: str = Field(description="the type's key (t0, t1, …)")
    weights_id: int
    prior: float = Field(description="the type's share of drivers (mixing weight)")
    probability: float = Field(description="posterior probability given the user's stored trips")


class UserTypeOut(BaseModel):
    user_id: str
    network: str
    trips: int = Field(description="the user's stored trips the posterior is computed from")
    most_probable: str | None = Field(description="the type of highest posterior (null with no trips: the prior)")
    types: list[DriverTypeOut]


# -- serialisers: domain answers as the schemas above ------------------------------------------------------
def next_turns_out(turns: NextTurns | None) -> NextTurnsOut | None:
    """The next turn's distribution as the API shows it."""
    if turns is None:
        return None
    out = [NextTurnOut(segment_id=t.segment, location=(t.lon, t.lat), probability=t.probability) for t in turns.turns]
    return NextTurnsOut(turns=out, ends_here=turns.ends_here)


def ending_out(chance: EndingChance | None) -> EndingSoonOut | None:
    """The chance the trip ends soon as the API shows it."""
    return None if chance is None else EndingSoonOut(within_m=chance.within_m, probability=chance.probability)


def destinations_out(
    found: list[Place], etas: dict[int, Duration] | None = None, now: float | None = None
) -> list[DestinationOut]:
    """The places as the API shows them; with ``etas`` (by place segment), the remaining time to each and,
    with ``now`` (the last point's time), the arrival time."""
    out = []
    for p in found:
        eta = (etas or {}).get(p.segment)
        interval = None if eta is None or eta.interval_s is None else tuple(round(v, 1) for v in eta.interval_s)
        out.append(
            DestinationOut(
                location=(round(p.lon, 6), round(p.lat, 6)),
                probability=significant(p.probability),
                segment_id=p.segment,
                remaining_s=None if eta is None else round(eta.mean_s, 1),
                remaining_interval_s=interval,  # type: ignore[arg-type]
                arrival_at=None if eta is None or now is None or now != now else round(now + eta.mean_s, 1),
            )
        )
    return out


def breaks_out(found: list[Break]) -> list[MatchBreak]:
    return [MatchBreak(after_point=b.after, before_point=b.before, reason=b.reason) for b in found]
