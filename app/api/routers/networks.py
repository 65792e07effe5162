"""GET /v1/networks and GET /v1/networks/{name}/segments: what is served, and its roads for drawing."""

from __future__ import annotations

import json
from typing import Annotated

import numpy as np
import polyline
from fastapi import APIRouter, Path, Query, Request, Response
from sqlalchemy import select

from app.api.deps import CallerDep, SessionDep, StateDep
from app.api.geometry import GeometryFormat
from app.api.schemas import NetworkOut, NetworksOut
from app.db import queries
from app.db.tables import ActiveWeights, Network
from app.services.predictor import LRU, ServedNetwork
from models.network.roads import ROAD_CLASSES

router = APIRouter(prefix="/v1/networks", tags=["networks"])

#: encoded segment collections by (name, version, format): a few MB for a city, built once per process and
#: kept for the last few (an older version's go)
_PAYLOADS: LRU[tuple[str, str, str], bytes] = LRU(4, "segments_payload")


def _segments_payload(served: ServedNetwork, fmt: GeometryFormat) -> bytes:
    """A GeoJSON FeatureCollection of every segment (a LineString, or its polyline6 / polyline string in place
    of the geometry), with its id, road class and length; coordinates to 6 decimals (polyline: 5)."""
    return _PAYLOADS.get_or_create((served.name, served.version, fmt), lambda: _encode_segments(served, fmt))


def _encode_segments(served: ServedNetwork, fmt: GeometryFormat) -> bytes:
    network = served.network
    rounded = np.round(network.geometry_lonlat, 6)
    offsets = network.geometry_offsets
    features = []
    for s in range(network.n_segments):
        line = rounded[offsets[s] : offsets[s + 1]]
        geometry: object
        if fmt in ("polyline6", "polyline"):
            geometry = polyline.encode([(lat, lon) for lon, lat in line.tolist()], 6 if fmt == "polyline6" else 5)
        else:
            geometry = {"type": "LineString", "coordinates": line.tolist()}
        features.append(
            {
                "type": "Feature",
                "geometry": geometry,
                "properties": {
                    "segment_id": s,
                    "road_class": ROAD_CLASSES[int(network.road_class[s])],
                    "length_m": round(float(network.length_m[s]), 1),
                },
            }
        )
    body = {
        "type": "FeatureCollection",
        "features": features,
        "properties": {"network": served.name, "version": served.version, "bbox": served.bbox},
    }
    return json.dumps(body, separators=(",", ":")).encode()


@router.get("", response_model=NetworksOut)
def list_networks(state: StateDep, db: SessionDep, _: CallerDep) -> NetworksOut:
    """The networks this deployment serves (the newest version of each name), with their extent and whether
    they have trained weights."""
    names = sorted(set(db.scalars(select(Network.name))))
    out = []
    for name in names:
        row = queries.get_network(db, name=name)
        trained = db.scalar(select(ActiveWeights.weights_id).where(ActiveWeights.network_id == row.id).limit(1))
        out.append(
            NetworkOut(
                name=name,
                version=row.version,
                segments=row.n_segments,
                bbox=state.predictor.registry.extent(row),
                trained=trained is not None,
                feature_names=list(row.feature_names),
            )
        )
    return NetworksOut(networks=out)


@router.get(
    "/{name}/segments",
    responses={200: {"content": {"application/json": {}}, "description": "a GeoJSON FeatureCollection"}},
)
def segments(
    name: Annotated[str, Path(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")],
    request: Request,
    state: StateDep,
    db: SessionDep,
    _: CallerDep,
    geometry: Annotated[
        GeometryFormat, Query(description="geojson LineStrings, polyline6 or polyline (precision 5) strings")
    ] = "geojson",
) -> Response:
    """Every road segment of a network as a GeoJSON FeatureCollection (``segment_id``, ``road_class``,
    ``length_m``) — the base layer of the map page. Cached by the client by its ETag (the network version)."""
    row = queries.get_network(db, name=name)
    etag = f'"{row.version}-{geometry}"'
    headers = {"ETag": etag, "Cache-Control": "private, max-age=3600"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    payload = _segments_payload(state.predictor.registry.network(row), geometry)
    return Response(payload, media_type="application/json", headers=headers)
