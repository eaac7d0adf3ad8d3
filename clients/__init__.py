"""Clients of the plan-v1 service: the library, the ``riskmap-client`` command, replay and load.

The library needs only the ``client`` extra (httpx, msgpack) beside the core (numpy, pydantic,
orjson)::

    from clients import PlanClient

    with PlanClient("http://127.0.0.1:8000") as client:
        result = client.plan(request)      # a plan-v1 dict or a riskmap.contract.PlanRequest
        result.trajectory                  # (30, 6) [t, x, y, yaw, v, a]

``docs/clients.md`` describes the API and every subcommand of ``riskmap-client``.
"""

from clients.client import (
    DEFAULT_URL,
    AsyncPlanClient,
    PlanClient,
    RetryEvent,
    RetryPolicy,
    build_document,
)
from clients.results import (
    TRAJECTORY_COLUMNS,
    BadRequestError,
    FieldError,
    InternalServerError,
    InvalidRequestError,
    NotFoundError,
    PayloadTooLargeError,
    PlanAnswer,
    PlanClientError,
    PlanConnectionError,
    PlanError,
    PlanRejectedError,
    PlanResponseError,
    PlanResult,
    PlanServerError,
    PlanTimeoutError,
    ReadyStatus,
    Samples,
    ServiceUnavailableError,
    UnauthorizedError,
    UnsupportedMediaTypeError,
)

__all__ = [
    "DEFAULT_URL",
    "TRAJECTORY_COLUMNS",
    "AsyncPlanClient",
    "BadRequestError",
    "FieldError",
    "InternalServerError",
    "InvalidRequestError",
    "NotFoundError",
    "PayloadTooLargeError",
    "PlanAnswer",
    "PlanClient",
    "PlanClientError",
    "PlanConnectionError",
    "PlanError",
    "PlanRejectedError",
    "PlanResponseError",
    "PlanResult",
    "PlanServerError",
    "PlanTimeoutError",
    "ReadyStatus",
    "RetryEvent",
    "RetryPolicy",
    "Samples",
    "ServiceUnavailableError",
    "UnauthorizedError",
    "UnsupportedMediaTypeError",
    "build_document",
]
