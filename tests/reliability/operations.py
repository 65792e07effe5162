"""The API against its own OpenAPI document: the check the two ``test_schemathesis_*`` files run,
one per backend, so that pytest-xdist runs the backends side by side (each takes ~4 min).

Generated requests (valid and invalid, ``PROCAB_SCHEMATHESIS_EXAMPLES`` per operation) go to the app in
process over a served world (a small city with trained weights, an admin key). Every schemathesis check is
on but one, replaced: no 5xx, every status documented, every body and header as documented, invalid
requests refused. A schema-valid request may still break a rule JSON Schema cannot state — no road within
50 m of a point, times that go backwards, a network or trip that does not exist, an incident that ends before
it starts or names segments the network lacks — so instead of
``positive_data_acceptance`` a schema-valid request may be refused only with a problem+json 4xx whose
``code`` and detail say which rule, never with a generic validation error of a documented constraint.
"""

from __future__ import annotations

import os
import time

import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance

from app.api import create_app

EXAMPLES = int(os.environ.get("PROCAB_SCHEMATHESIS_EXAMPLES", "400"))
#: codes of the rules a schema cannot express
DOMAIN_CODES = {"NoSegment", "NoRoute", "NotFound", "Conflict", "PointConflict", "TripEnded", "InvalidValue"}
#: what an InvalidValue for schema-valid data may be about (never a type, a bound or a required field)
DOMAIN_RULES = ("earlier than", "must not decrease", "needs a non-empty users list", "no trips are stored",
                "NUL", "say which network", "is more than", "is outside", "must be finite",
                "must be after starts_at", "lasts at most", "has segments 0..", "has its midpoint inside",
                "need a full training", "is named twice", "no user has the attribute", "unknown features",
                "need attributes")  # fmt: skip


def every_operation_answers_as_documented(world) -> None:  # type: ignore[no-untyped-def]
    app = create_app(world.settings())
    failures: list[str] = []
    calls = 0
    with TestClient(app) as client:  # runs the lifespan: networks preloaded
        # Ready first: the warm-up thread compiles the kernels on a cold cache while schemathesis imports (and
        # pytest rewrites) its lazily loaded modules, and CPython 3.11.7 can fail a parse that runs beside another
        # thread's compilation ("AST constructor recursion depth mismatch", python/cpython#106905).
        deadline = time.monotonic() + 300
        while client.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline, "the served world never became ready"
            time.sleep(0.2)
        schema = schemathesis.openapi.from_asgi("/openapi.json", app)
        for result in schema.get_all_operations():
            operation = result.ok()

            @given(case=operation.as_strategy())
            @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), database=None)
            def check(case):  # type: ignore[no-untyped-def]
                nonlocal calls
                calls += 1
                response = case.call(headers=world.headers())
                case.validate_response(response, excluded_checks=[positive_data_acceptance])
                if 400 <= response.status_code < 500 and case.meta is not None and _is_positive(case):
                    body = response.json()
                    assert body.get("code") in DOMAIN_CODES, f"schema-valid request refused: {body}"
                    if body["code"] == "InvalidValue":
                        assert any(rule in body["detail"] for rule in DOMAIN_RULES), (
                            f"schema-valid request refused as invalid: {body['detail']} ({case.as_curl_command()})"
                        )

            try:
                check()
            except (Exception, BaseExceptionGroup) as exc:  # every operation is tried; failures reported together
                failures.append(f"{operation.method.upper()} {operation.path}: {_summary(exc)}")
    print(f"schemathesis: {calls} generated requests")
    assert calls >= (5000 if EXAMPLES >= 400 else EXAMPLES)  # the bar: ≥ 5,000 requests per backend
    assert not failures, "\n\n".join(failures)


def _is_positive(case) -> bool:  # type: ignore[no-untyped-def]
    """Whether schemathesis generated this case to be valid under the schema."""
    generation = getattr(case.meta, "generation", None)
    mode = getattr(generation, "mode", None)
    return str(getattr(mode, "value", mode)).lower() == "positive"


def _summary(exc: BaseException) -> str:
    """The failures' names and the first lines of their evidence."""
    text = str(exc)
    for sub in getattr(exc, "exceptions", ()):
        text += "\n" + str(sub)[:600]
    return text[:3000]
