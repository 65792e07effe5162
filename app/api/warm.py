"""The API's share of start-up's warm-up (``app.services.warmup``): each request handler that answers on a
network called once in-process, as a request would call it, so that what only the API layer does — the key
lookup's statement, the queries of a known user, route geometry and serialisation — is paid before readiness.
Nothing is stored: the handlers called only read."""

from __future__ import annotations

import json
from collections.abc import Callable

from sqlalchemy.orm import Session

from app.api.deps import AppState, Caller, authenticate
from app.api.errors import ApiError
from app.api.routers.destinations import predict
from app.api.routers.routes import PathDensityQuery, RoutesQuery, path_density, routes
from app.api.schemas import PredictIn
from app.db.tables import Network
from app.services.warmup import WARM_STEP_S, warm_points

#: the user the warm-up asks for (no such user: the answers come from the network's default weights row)
WARM_USER = "procab-warm-up"
#: the warm-up's own caller: an admin, known only inside this process (it never passes through authentication)
WARM_CALLER = Caller(None, "admin", None)


def warm_handlers(state: AppState) -> Callable[[Session, Network], None]:
    """The step ``Warmup`` runs for each network: the routes, path-density and predict handlers called once."""

    def run(session: Session, row: Network) -> None:
        try:  # the key lookup's statement, through the path every request takes
            authenticate(state, session, "Bearer procab-warm-up-is-not-a-key")
        except ApiError:
            pass
        session.close()  # detaches what it loaded (a rollback would expire rows other requests share)
        user = WARM_USER  # unknown: served the network's default row, which the warm-up has built
        served = state.predictor.registry.network(row)
        (lon0, lat0), (lon1, lat1) = warm_points(served)
        ends = {"origin": f"{lon0:.6f},{lat0:.6f}", "destination": f"{lon1:.6f},{lat1:.6f}"}
        trained = state.predictor.registry.resolve(session, row, None, need_weights=False).weights_or_none
        line: list[list[float]] = []
        for profile in ("fastest", "shortest", *(("personalized",) if trained is not None else ())):
            query = RoutesQuery(**ends, user_id=user, network=row.name, profile=profile, alternatives=2)  # type: ignore[arg-type]
            answer = routes(query, state, session, WARM_CALLER)
            line = json.loads(bytes(answer.body))["routes"][0]["geometry"]["coordinates"]
        session.close()  # detaches what it loaded (a rollback would expire rows other requests share)
        if trained is None or len(line) < 2:
            return
        path_density(PathDensityQuery(**ends, user_id=user, network=row.name), state, session, WARM_CALLER)  # type: ignore[arg-type]
        chosen = line[:: max(1, len(line) // 12)][:12]
        points = [[lon, lat, 1.8e9 + WARM_STEP_S * i] for i, (lon, lat) in enumerate(chosen)]
        predict(PredictIn(user_id=user, network=row.name, points=points), state, session, WARM_CALLER)  # type: ignore[arg-type]
        session.close()  # detaches what it loaded (a rollback would expire rows other requests share)

    return run
