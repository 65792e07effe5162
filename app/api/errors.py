"""The one place where errors become HTTP responses: RFC 9457 problem+json with an OSRM-like ``code``."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy import exc as sa_exc
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.db.queries import NotFoundError, PointConflictError, ScopeBusyError
from app.io.artifacts import ArtifactError
from app.services.networks import NetworkCapacityError, NetworkLoadingError
from app.services.predictor import NoSegmentError
from app.web.build import AssetsMissingError
from models.errors import DivergentRewardError, ProcabError
from models.network.planning import NoRouteError

PROBLEM = "application/problem+json"

#: every ``code`` a problem+json answer may carry, and what it means (the OpenAPI document lists them)
ERROR_CODES: dict[str, str] = {
    "InvalidValue": "400: an input is wrong; `errors` names the field and says what to fix",
    "NoSegment": "400: a coordinate is too far from every road (the detail says where the network lies)",
    "NoRoute": "400: no road route joins the two points",
    "Unauthorized": "401: no API key, or an unknown one",
    "Forbidden": "403: the key may not do this (another user's data, or an admin route)",
    "NotFound": "404: what the request names does not exist (a network, a trip, a job, weights, a path)",
    "MethodNotAllowed": "405: the path exists, not with this method (`Allow` lists the ones it takes)",
    "RequestTimeout": "408: the request's head or body did not arrive in time",
    "Conflict": "409: the request conflicts with the stored state (e.g. a job already runs on the scope)",
    "PointConflict": "409: a point's seq is stored with other coordinates (nothing was stored)",
    "TripEnded": "409: the live trip has ended and takes no more points",
    "BodyTooLarge": "413: the body is larger than the server accepts",
    "UnsupportedMediaType": "415: the body is not JSON",
    "TooManyRequests": "429: this key sent too many requests; retry after `Retry-After` seconds",
    "InvalidWeights": "503: the weights serving this user are outside the convergence margin",
    "AssetsMissing": "503: the map page's front-end files were not built (`make install`)",
    "DatabaseUnavailable": "503: the database cannot be reached or cannot write now (restarting, a full disk); "
    "nothing was half-stored; retry after `Retry-After` seconds",
    "NetworkLoading": "503: the network is still loading in this process; retry after `Retry-After` seconds",
    "NetworkCapacity": "503: the network does not fit in this process's network memory (the detail names the "
    "setting) beside the networks in use; retry after `Retry-After` seconds",
    "Error": "any other HTTP error (the status says which)",
}


class ApiError(Exception):
    """An error with its HTTP status and code; ``field`` names the offending input when there is one."""

    def __init__(
        self, status: int, code: str, detail: str, *, field: str | None = None, headers: dict[str, str] | None = None
    ) -> None:
        super().__init__(detail)
        self.status, self.code, self.detail, self.field = status, code, detail, field
        self.headers = headers or {}


def unauthorized(detail: str) -> ApiError:
    return ApiError(401, "Unauthorized", detail)


def forbidden(detail: str) -> ApiError:
    return ApiError(403, "Forbidden", detail)


def invalid(field: str, detail: str) -> ApiError:
    return ApiError(400, "InvalidValue", f"{field}: {detail}", field=field)


def too_many(detail: str, retry_after_s: float) -> ApiError:
    seconds = max(1, math.ceil(retry_after_s))
    return ApiError(429, "TooManyRequests", f"{detail}; retry in {seconds} s", headers={"Retry-After": str(seconds)})


def too_deep(path: str) -> JSONResponse:
    """The answer to a JSON body nested deeper than the parser goes."""
    detail = "request: the JSON body is nested too deeply (points are [lon, lat, t] arrays inside one list)"
    return problem(400, "InvalidValue", detail, instance=path, errors=[{"field": "request", "message": detail}])


def unparsable_body(cause: ValueError) -> str:
    """Why a body could not be read, in words: bytes that are not UTF-8, or an integer too long to read."""
    if isinstance(cause, UnicodeDecodeError):
        return f"the body is not valid JSON: byte {cause.start + 1} is not UTF-8 (send the body in UTF-8)"
    if "digits" in str(cause):  # Python's int-from-string limit
        return "the body is not valid JSON: a number has more digits than the server reads"
    return f"the body is not valid JSON: {cause}"


def _message(error: dict[str, Any], document: Any = None) -> str:
    """A validation error's message in words: JSON syntax errors by line and column of ``document`` (the body
    as received), no library prefixes."""
    if error.get("type") == "json_invalid":
        cause = (error.get("ctx") or {}).get("error") or "a syntax error"
        at = [part for part in error.get("loc", ()) if isinstance(part, int)]
        return f"the body is not valid JSON: {cause}" + (_json_position(document, at[0]) if at else "")
    if error.get("type") == "string_pattern_mismatch":
        from app.api.schemas import PATTERN_WORDS  # the schemas name their patterns

        words = PATTERN_WORDS.get((error.get("ctx") or {}).get("pattern", ""))
        if words:
            return words
    return str(error.get("msg", "invalid")).removeprefix("Value error, ")


def _json_position(document: Any, position: int) -> str:
    """ " at line L, column C" of character ``position`` in ``document`` (as json.JSONDecodeError counts them),
    or " at character N" when the document is not at hand."""
    if isinstance(document, bytes):
        document = document.decode("utf-8", "replace")
    if not isinstance(document, str) or not 0 <= position <= len(document):
        return f" at character {position + 1}"
    line = document.count("\n", 0, position) + 1
    column = position - document.rfind("\n", 0, position)
    return f" at line {line}, column {column}"


#: a point's coordinates by their index in [lon, lat, t]
_POINT_PARTS = ("longitude", "latitude", "time t")
#: validation errors that say a value has the wrong shape for one member of a union
_SHAPE_ERRORS = {"model_type", "model_attributes_type", "dict_type", "tuple_type", "list_type"}
_POINT_SHAPE = 'a point is [lon, lat, t] or {"lon": …, "lat": …, "t": …}'


def _union_tag(part: Any) -> bool:
    """Whether a location part names a member of a union (pydantic's "tuple[…]" or a model's class name)
    rather than a field: fields are snake_case."""
    return isinstance(part, str) and ("[" in part or part[:1].isupper())


def _bound_words(error: dict[str, Any]) -> str | None:
    """A bound or type error in words ("must be at most 90"), None for any other kind."""
    ctx, kind = error.get("ctx") or {}, error.get("type")

    def bound(name: str) -> str:
        value = ctx.get(name)
        return f"{value:g}" if isinstance(value, int | float) else str(value)

    return {
        "less_than_equal": f"must be at most {bound('le')}",
        "less_than": f"must be less than {bound('lt')}",
        "greater_than_equal": f"must be at least {bound('ge')}",
        "greater_than": f"must be more than {bound('gt')}",
        "missing": "is missing",
        "float_type": "must be a number",
        "float_parsing": "must be a number",
        "finite_number": "must be a finite number",
    }.get(str(kind))


def field_errors(errors: Sequence[dict[str, Any]], document: Any = None) -> list[dict[str, str]]:
    """Pydantic's errors as ``{"field", "message"}`` a user can act on: a union's members (a point given as an
    array or an object) answered by the member the value was meant for, a point's coordinate named (points.3:
    latitude must be at most 90, got 95), JSON syntax errors by line and column of ``document``."""
    groups: dict[tuple[Any, ...], list[tuple[tuple[Any, ...], dict[str, Any]]]] = {}
    plain: list[tuple[tuple[Any, ...], dict[str, Any]]] = []
    for error in errors:
        loc = tuple(part for part in error.get("loc", ()) if part not in ("body", "query", "path"))
        if error.get("type") == "json_invalid":  # its location is a character offset, not a field
            plain.append(((), error))
            continue
        tags = [k for k, part in enumerate(loc) if _union_tag(part)]
        if not tags:
            plain.append((loc, error))
            continue
        prefix = loc[: tags[0]]
        groups.setdefault(prefix, []).append((tuple(p for p in loc if not _union_tag(p)), error))
    out = [{"field": ".".join(map(str, loc)) or "request", "message": _message(e, document)} for loc, e in plain]
    for prefix, members in groups.items():
        meant = [(loc, e) for loc, e in members if not (e.get("type") in _SHAPE_ERRORS and loc == prefix)]
        is_point = len(prefix) == 2 and prefix[0] == "points"
        field = ".".join(map(str, prefix))
        if not meant:  # the value fits no member: say what the members are
            got = members[0][1].get("input")
            shape = _POINT_SHAPE if is_point else "its shape is not one the schema allows"
            out.append({"field": field, "message": f"{shape} (got {got!r})"[:300]})
            continue
        for loc, error in meant:
            rest = loc[len(prefix) :]
            words = _bound_words(error)
            if is_point and rest and words is not None:
                part = rest[0]
                names = dict(enumerate(_POINT_PARTS)) | dict(zip(("lon", "lat", "t"), _POINT_PARTS, strict=True))
                name = names.get(part, str(part))
                got = "" if error.get("type") == "missing" else f" (got {error.get('input')!r})"
                out.append({"field": field, "message": f"{name} {words}{got}; {_POINT_SHAPE}"})
            else:
                out.append({"field": ".".join(map(str, loc)), "message": _message(error, document)})
    return out


def not_found(detail: str) -> ApiError:
    return ApiError(404, "NotFound", detail)


_TITLES = {
    400: "Bad Request",
    401: "Unauthorized",
    403: "Forbidden",
    404: "Not Found",
    405: "Method Not Allowed",
    408: "Request Timeout",
    415: "Unsupported Media Type",
    429: "Too Many Requests",
    409: "Conflict",
    413: "Content Too Large",
    422: "Unprocessable Content",
    500: "Internal Server Error",
    503: "Service Unavailable",
}


def problem(
    status: int, code: str, detail: str, *, instance: str | None = None, errors: list[dict[str, Any]] | None = None
) -> JSONResponse:
    body: dict[str, Any] = {
        "type": f"https://procab.dev/problems/{code}",
        "title": _TITLES.get(status, "Error"),
        "status": status,
        "code": code,
        "detail": detail,
    }
    if instance:
        body["instance"] = instance
    if errors:
        body["errors"] = errors
    headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
    return JSONResponse(body, status_code=status, media_type=PROBLEM, headers=headers)


#: each domain error's status and problem code, most specific first (the first match wins); any other
#: ``ProcabError`` is a 400 InvalidValue
_DOMAIN_PROBLEMS: tuple[tuple[type[ProcabError] | tuple[type[ProcabError], ...], int, str], ...] = (
    (NoRouteError, 400, "NoRoute"),
    (NoSegmentError, 400, "NoSegment"),
    ((NotFoundError, ArtifactError), 404, "NotFound"),
    (ScopeBusyError, 409, "Conflict"),
    (PointConflictError, 409, "PointConflict"),
    (DivergentRewardError, 503, "InvalidWeights"),
    (AssetsMissingError, 503, "AssetsMissing"),
    (NetworkLoadingError, 503, "NetworkLoading"),
    (NetworkCapacityError, 503, "NetworkCapacity"),
)


def _domain(exc: ProcabError) -> tuple[int, str]:
    for kinds, status, code in _DOMAIN_PROBLEMS:
        if isinstance(exc, kinds):
            return status, code
    return 400, "InvalidValue"


#: seconds a client should wait before retrying when the database is unavailable
DATABASE_RETRY_S = 2


def database_problem(exc: BaseException, path: str) -> JSONResponse | None:
    """A 503 ``DatabaseUnavailable`` for an error that says the database cannot be used now (a connection
    refused or lost, the pool exhausted, SQLite's locked file or full disk), else None. The transaction was
    rolled back: nothing it wrote is stored."""
    if isinstance(exc, sa_exc.TimeoutError):
        detail = "the database is busy: no connection became free in time"
    elif isinstance(exc, sa_exc.OperationalError | sa_exc.InterfaceError | sa_exc.DisconnectionError) or (
        isinstance(exc, sa_exc.DBAPIError) and exc.connection_invalidated
    ):
        cause = str(getattr(exc, "orig", exc)).lower()
        if "disk is full" in cause or "no space left" in cause:
            detail = "the database cannot store more: its disk is full"
        elif "locked" in cause:
            detail = "the database is busy (locked by another writer)"
        else:
            detail = "the database is unavailable (restarting or unreachable)"
    else:
        return None
    response = problem(503, "DatabaseUnavailable", f"{detail}; nothing was stored, retry shortly", instance=path)
    response.headers["Retry-After"] = str(DATABASE_RETRY_S)
    return response


def api_problem(exc: ApiError, path: str) -> JSONResponse:
    """The answer to an ``ApiError`` raised while serving ``path``."""
    errors = [{"field": exc.field, "message": exc.detail}] if exc.field else None
    response = problem(exc.status, exc.code, exc.detail, instance=path, errors=errors)
    response.headers.update(exc.headers)
    return response


def domain_problem(exc: ProcabError, path: str) -> JSONResponse:
    """The answer to a domain error (``models.errors.ProcabError``) raised while serving ``path``."""
    status, code = _domain(exc)
    field = getattr(exc, "field", None)
    errors = [{"field": field, "message": str(exc)}] if field else None
    response = problem(status, code, str(exc), instance=path, errors=errors)
    retry = getattr(exc, "retry_after_s", None)
    if retry is not None:
        response.headers["Retry-After"] = str(max(1, math.ceil(retry)))
    return response


def install(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def api_error(request: Request, exc: ApiError) -> JSONResponse:
        return api_problem(exc, request.url.path)

    @app.exception_handler(ProcabError)
    async def domain_error(request: Request, exc: ProcabError) -> JSONResponse:
        return domain_problem(exc, request.url.path)

    @app.exception_handler(sa_exc.SQLAlchemyError)
    async def database_error(request: Request, exc: sa_exc.SQLAlchemyError) -> JSONResponse:
        answer = database_problem(exc, request.url.path)
        if answer is None:
            raise exc  # any other database error is a defect: the server's 500
        return answer

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = field_errors(exc.errors(), exc.body)
        detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors[:5])
        return problem(400, "InvalidValue", detail, instance=request.url.path, errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if isinstance(exc.__cause__, RecursionError):  # FastAPI's "error parsing the body" of a too-deep JSON
            return too_deep(request.url.path)
        if exc.status_code == 400 and isinstance(exc.__cause__, ValueError):  # the body's bytes or numbers
            detail = f"request: {unparsable_body(exc.__cause__)}"
            errors = [{"field": "request", "message": detail.removeprefix("request: ")}]
            return problem(400, "InvalidValue", detail, instance=request.url.path, errors=errors)
        code = {
            400: "InvalidValue", 401: "Unauthorized", 403: "Forbidden", 404: "NotFound", 405: "MethodNotAllowed",
            413: "BodyTooLarge", 415: "UnsupportedMediaType",
        }.get(exc.status_code, "Error")  # fmt: skip
        response = problem(exc.status_code, code, str(exc.detail), instance=request.url.path)
        for name, value in (exc.headers or {}).items():  # e.g. Allow on a 405
            response.headers[name] = value
        return response


#: statuses an operation may answer besides its success, and when (used for the OpenAPI document)
_PROBLEM_STATUSES = {
    400: "a bad input: the field is named in `errors`",
    401: "no API key, or an unknown one",
    403: "the key may not do this (another user's data, or an admin route)",
    404: "what the request names does not exist (a network, a trip, a job, weights)",
    409: "the request conflicts with the stored state (see `code`)",
    413: "the body is larger than the server accepts",
    415: "the body is not JSON",
    429: "this key sent too many requests: retry after `Retry-After` seconds",
    503: "not servable now: the weights are outside the convergence margin, or the network is loading or "
    "does not fit (see `code`; `Retry-After` when retrying helps)",
}
_CONFLICTS = {("post", "/v1/admin/retrain"), ("post", "/v1/trips/{trip_id}/points")}
_MODEL_ROUTES = ("/v1/routes", "/v1/path-density", "/v1/destinations/predict", "/v1/trips")
_OPEN = {"/healthz", "/readyz", "/metrics"}


def document_problems(schema: dict[str, Any]) -> dict[str, Any]:
    """The OpenAPI document as the server behaves: every error is problem+json with the statuses above
    (FastAPI lists a 422 the server never sends: validation errors are 400s)."""
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    components["Problem"] = {
        "type": "object",
        "required": ["type", "title", "status", "code", "detail"],
        "properties": {
            "type": {"type": "string"},
            "title": {"type": "string"},
            "status": {"type": "integer"},
            "code": {
                "type": "string",
                "enum": list(ERROR_CODES),
                "description": "machine-readable: "
                + "; ".join(f"{code} ({meaning})" for code, meaning in ERROR_CODES.items()),
            },
            "detail": {"type": "string"},
            "instance": {"type": "string"},
            "errors": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {"field": {"type": "string"}, "message": {"type": "string"}},
                },
            },
        },
    }
    for component in ("HTTPValidationError", "ValidationError"):
        components.pop(component, None)
    for path, operations in schema.get("paths", {}).items():
        for method, operation in operations.items():
            responses = operation.setdefault("responses", {})
            responses.pop("422", None)
            if path in _OPEN:
                continue
            statuses = [400, 401, 403, 404, 429]
            if (method, path) in _CONFLICTS:
                statuses.append(409)
            if "requestBody" in operation or method in ("post", "put", "patch"):
                statuses += [413, 415]
            if path.startswith(_MODEL_ROUTES):
                statuses.append(503)
            for status in statuses:
                responses.setdefault(
                    str(status),
                    {
                        "description": _PROBLEM_STATUSES[status],
                        "content": {PROBLEM: {"schema": {"$ref": "#/components/schemas/Problem"}}},
                    },
                )
    return schema
