"""``POST /v1/plan`` and its alias ``POST /plan``: the raw body goes to :mod:`service.pipeline`.

The route reads the body itself (JSON or msgpack), so the OpenAPI request and response schemas
are declared here by hand (``openapi_extra``, ``responses``) from the contract's models.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import Response

from riskmap.contract import ErrorResponse, PlanResponse
from service.api.deps import ApiKeyDep, LimiterDep, MetricsDep, RuntimeDep
from service.codecs import MEDIA_TYPES
from service.pipeline import handle_plan

router = APIRouter(tags=["plan"], dependencies=[ApiKeyDep])


def _content(name: str) -> dict[str, Any]:
    return {mt: {"schema": {"$ref": f"#/components/schemas/{name}"}} for mt in MEDIA_TYPES}


def _error(description: str) -> dict[str, Any]:
    return {
        "model": ErrorResponse,
        "description": description,
        "content": _content("ErrorResponse"),
    }


PLAN_OPENAPI: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "description": "A plan-v1 request, as JSON or msgpack (the same document).",
        "content": _content("PlanRequest"),
    }
}
PLAN_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "model": PlanResponse,
        "description": (
            "The plan, encoded as the request was unless Accept asks for the other encoding; "
            "the stage timings also come in the Server-Timing header."
        ),
        "content": _content("PlanResponse"),
        "headers": {"Server-Timing": {"schema": {"type": "string"}}},
    },
    400: _error("Malformed JSON or msgpack (NaN tokens, extension types, trailing bytes)."),
    401: _error("An API key is configured and the request did not carry it."),
    408: _error("The body did not arrive within the body timeout (RISKMAP_BODY_TIMEOUT_S)."),
    413: _error("The body is over the size limit (checked before it is parsed)."),
    415: _error("Content-Type is neither JSON nor msgpack."),
    422: _error(
        "Invalid request: `errors` locates the bad fields (at most 20; `errors_omitted` counts "
        "the rest)."
    ),
    500: _error("Unexpected error; the worker keeps serving."),
    503: _error(
        "Warming up, overloaded, or too many request bytes being read: retry after the "
        "Retry-After header's seconds."
    ),
}


async def _plan(
    request: Request, runtime: RuntimeDep, limiter: LimiterDep, metrics: MetricsDep
) -> Response:
    return await handle_plan(request, runtime, limiter, metrics)


router.add_api_route(
    "/v1/plan",
    _plan,
    methods=["POST"],
    summary="Plan one cycle (plan-v1)",
    operation_id="plan_v1",
    openapi_extra=PLAN_OPENAPI,
    responses=PLAN_RESPONSES,
    response_class=Response,
)
router.add_api_route(
    "/plan",
    _plan,
    methods=["POST"],
    summary="Plan one cycle (alias of /v1/plan, the current version)",
    operation_id="plan",
    openapi_extra=PLAN_OPENAPI,
    responses=PLAN_RESPONSES,
    response_class=Response,
)
