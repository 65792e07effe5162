"""POST /v1/destinations/predict and POST /v1/match (stateless)."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter

from app.api.deps import CallerDep, SessionDep, StateDep
from app.api.geometry import path_geometry
from app.api.routers.common import weights_used
from app.api.schemas import DestinationOut, MatchedOut, MatchedPoint, MatchIn, MatchOut, PredictIn, PredictOut
from models.destinations import Place
from models.trace import Trace

router = APIRouter(prefix="/v1", tags=["destinations"])


def destinations_out(found: list[Place]) -> list[DestinationOut]:
    return [
        DestinationOut(location=(round(p.lon, 6), round(p.lat, 6)), probability=p.probability, segment_id=p.segment)
        for p in found
    ]


@router.post("/destinations/predict", response_model=PredictOut)
def predict(body: PredictIn, state: StateDep, db: SessionDep, who: CallerDep) -> PredictOut:
    """Where is this partial trip going? The top-k places, P(g | trip so far) ∝ P(g) Z(x→g) / Z(o→g)."""
    who.act_for(body.user_id)
    resolved = state.predictor.resolve(db, body.network, body.user_id)
    trace = Trace("request", np.asarray(body.points, dtype=np.float64), body.user_id)
    found, guess, matched = state.predictor.predict_destinations(db, resolved, body.user_id, trace, body.k)
    path = matched.segments
    return PredictOut(
        destinations=destinations_out(found),
        best_guess=guess,
        matched=MatchedOut(segments=[int(s) for s in path], current_segment=int(path[-1]) if path.size else None),
        weights=weights_used(resolved),
    )


@router.post("/match", response_model=MatchOut)
def match(body: MatchIn, state: StateDep, db: SessionDep, who: CallerDep) -> MatchOut:
    """Map matching as a service: the matched segment path (longest connected piece), its geometry and
    each point's matched position."""
    served = state.predictor.network(state.predictor.network_row(db, body.network))
    trace = Trace("request", np.asarray(body.points, dtype=np.float64))
    with served.matcher() as matcher:
        result = matcher.match(trace)
    points: list[MatchedPoint | None] = []
    for i in range(trace.n_points):
        segment = int(result.point_segment[i])
        if segment < 0:
            points.append(None)
            continue
        lon, lat = result.point_lonlat[i]
        points.append(
            MatchedPoint(
                location=(round(float(lon), 6), round(float(lat), 6)),
                segment_id=segment,
                distance_m=round(float(result.point_distance[i]), 2),
            )
        )
    return MatchOut(
        segments=[int(s) for s in result.segments],
        geometry=path_geometry(served.network, result.segments, "geojson"),
        points=points,
        matched_share=result.matched_share,
        breaks=result.breaks,
    )
