"""POST /v1/destinations/predict and POST /v1/match (stateless)."""

from __future__ import annotations

import json

import numpy as np
from fastapi import APIRouter, HTTPException, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.constants import REF_TEMPLATE
from pydantic import ValidationError
from sqlalchemy.orm import Session

from app.api.deps import AppState, CallerDep, SessionDep, StateDep
from app.api.geometry import path_geometry
from app.api.hot import fast_path
from app.api.routers.common import answer, weights_used
from app.api.schemas import (
    MatchedOut,
    MatchedPoint,
    MatchIn,
    MatchOut,
    MatchPiece,
    PredictIn,
    PredictOut,
    breaks_out,
    destinations_out,
    ending_out,
    next_turns_out,
)
from models.matching.trace import Trace

router = APIRouter(prefix="/v1", tags=["destinations"])


@router.post("/destinations/predict", response_model=PredictOut)
@fast_path()
def predict(body: PredictIn, state: StateDep, db: SessionDep, who: CallerDep) -> Response:
    """Where is this partial trip going? The top-k places, P(g | trip so far) ∝ P(g) Z(x→g) / Z(o→g)."""
    who.act_for(body.user_id)
    resolved = state.predictor.registry.resolve(db, body.network, body.user_id)
    trace = Trace("request", np.asarray(body.points, dtype=np.float64), body.user_id)
    times = state.predictor.registry.times(db, resolved)
    found, matched = state.predictor.destinations.predict(db, resolved, body.user_id, trace, body.k, times)
    path = matched.pieces[-1].segments
    last_t = float(trace.points[-1, 2])
    return answer(
        PredictOut(
            destinations=destinations_out(found.places, found.etas, last_t),
            best_guess=found.best_guess,
            ending_soon=ending_out(found.ending_soon),
            next_turns=next_turns_out(found.next_turns),
            matched=MatchedOut(
                segments=[int(s) for s in path],
                current_segment=int(path[-1]) if path.size else None,
                breaks=breaks_out(matched.break_points),
            ),
            weights=weights_used(resolved),
        )
    )


#: the body of POST /v1/match as OpenAPI shows it (the handler parses it itself, off the event loop)
_MATCH_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {"schema": MatchIn.model_json_schema(ref_template=REF_TEMPLATE)}},
    }
}


def _parse_match(raw: bytes) -> MatchIn:
    """The request body as ``MatchIn``, validated as FastAPI validates bodies (400s name the field)."""
    try:
        document = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise RequestValidationError(
            [{"type": "json_invalid", "loc": ("body", exc.pos), "msg": "JSON", "ctx": {"error": exc.msg}}], body=exc.doc
        ) from None
    except ValueError as exc:  # bytes that are not UTF-8, a number too long to read: the other paths' answer
        raise HTTPException(400, "There was an error parsing the body") from exc
    except RecursionError:
        raise RequestValidationError(
            [{"type": "too_deep", "loc": ("body",), "msg": "the JSON body is nested too deeply"}]
        ) from None
    try:
        return MatchIn.model_validate(document)
    except ValidationError as exc:
        raise RequestValidationError([{**e, "loc": ("body", *e["loc"])} for e in exc.errors()]) from None


@router.post("/match", response_model=MatchOut, openapi_extra=_MATCH_BODY)
async def match(request: Request, state: StateDep, db: SessionDep, who: CallerDep) -> MatchOut:
    """Map matching as a service: every connected piece of the match (segments, geometry, the points it
    covers), where and why the trace broke between pieces, and each point's matched position; ``segments``
    and ``geometry`` repeat the longest piece. Traces of up to 200,000 points (a body of up to
    ``PROCAB_MAX_MATCH_BODY_BYTES``, 16 MiB), matched in bounded memory; the body is parsed and matched off
    the event loop."""
    raw = await request.body()
    return await run_in_threadpool(_match, raw, state, db)


def _match(raw: bytes, state: AppState, db: Session) -> MatchOut:
    body = _parse_match(raw)
    served = state.predictor.registry.network(state.predictor.registry.network_row(db, body.network))
    trace = Trace("request", np.asarray(body.points, dtype=np.float64))
    result = served.match_trace(trace)  # no point near any road: a 400, as predict answers it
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
                distance_m=round(float(result.point_distance[i]), 1),
            )
        )
    network = served.network
    pieces = [
        MatchPiece(
            segments=[int(s) for s in piece.segments],
            geometry=path_geometry(network, piece.segments, "geojson"),
            first_point=int(piece.point_indices[0]),
            last_point=int(piece.point_indices[-1]),
            distance_m=round(float(network.length_m[piece.segments].sum()), 1),
        )
        for piece in result.pieces
    ]
    return MatchOut(
        segments=[int(s) for s in result.segments],
        geometry=path_geometry(network, result.segments, "geojson"),
        pieces=pieces,
        points=points,
        matched_share=result.matched_share,
        breaks=result.breaks,
        break_points=breaks_out(result.break_points),
    )
