"""The service's error type and the exception handlers that answer every error the same way.

Every error body is ``{"detail": "...", "errors": [{"loc": [...], "msg": "...", "type": "..."}]}``
(``errors`` may be empty; ``"errors_omitted": N`` is added where more errors were found than the
``MAX_ISSUES`` listed), encoded as JSON or msgpack as negotiated (:mod:`service.codecs`).

Every error body is bounded (a few kilobytes: at most ``MAX_ISSUES`` errors, each message and
location cut, ``detail`` cut to ``MAX_DETAIL_CHARS``). Bodies whose size depends on the request
(400 and 422 from decoding) are encoded in the worker thread that decoded it
(:meth:`ServiceError.encoded`); the others are small fixed documents.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

from riskmap.errors import MAX_ISSUES, FieldIssue, RequestError
from service import codecs

logger = logging.getLogger("service")
MAX_DETAIL_CHARS = 2000


def _cut(text: str) -> str:
    return text if len(text) <= MAX_DETAIL_CHARS else text[: MAX_DETAIL_CHARS - 1] + "…"


def error_document(
    detail: str, errors: Sequence[Mapping[str, Any]] = (), omitted: int = 0
) -> dict[str, Any]:
    """The contract's error body: at most ``MAX_ISSUES`` errors, each cut to size."""
    items = [
        FieldIssue(tuple(e.get("loc", ())), str(e.get("msg", "")), str(e.get("type", ""))).as_dict()
        for e in list(errors)[:MAX_ISSUES]
    ]
    omitted += max(len(errors) - MAX_ISSUES, 0)
    doc: dict[str, Any] = {"detail": _cut(detail), "errors": items}
    if omitted > 0:
        doc["errors_omitted"] = omitted
    return doc


class ServiceError(Exception):
    """An error answered with ``status`` and the contract's error body.

    Attributes:
        status: HTTP status code.
        detail: human-readable summary.
        errors: one ``{"loc", "msg", "type"}`` per bad field (may be empty).
        headers: extra response headers (``Retry-After``, ``WWW-Authenticate``).
    """

    def __init__(
        self,
        status: int,
        detail: str,
        errors: Sequence[Mapping[str, Any]] = (),
        headers: Mapping[str, str] | None = None,
        omitted: int = 0,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.errors = [dict(e) for e in errors[:MAX_ISSUES]]
        self.omitted = omitted + max(len(errors) - MAX_ISSUES, 0)
        self.headers = dict(headers or {})
        self.body: tuple[bytes, str] | None = None  # pre-encoded (body, media type)

    @classmethod
    def from_request_error(cls, exc: RequestError) -> ServiceError:
        """422 with the locations of the bad fields of the core's :class:`RequestError` (at
        most ``MAX_ISSUES``, the others counted in ``errors_omitted``)."""
        return cls(422, str(exc), [issue.as_dict() for issue in exc.issues], omitted=exc.omitted)

    def document(self) -> dict[str, Any]:
        return error_document(self.detail, self.errors, self.omitted)

    def encoded(self, neg: codecs.Negotiated) -> ServiceError:
        """This error with its body encoded now, as ``neg`` says (call it off the event loop)."""
        self.body = (codecs.encode(self.document(), neg.encoding), neg.media_type)
        return self


def error_response(
    request: Request,
    status: int,
    detail: str,
    errors: Sequence[Mapping[str, Any]] = (),
    headers: Mapping[str, str] | None = None,
) -> Response:
    """The contract's error body, encoded as the request's headers negotiate."""
    neg = codecs.negotiate_error(request.headers.get("content-type"), request.headers.get("accept"))
    body = codecs.encode(error_document(detail, errors), neg.encoding)
    return Response(
        body, status_code=status, media_type=neg.media_type, headers=dict(headers or {})
    )


async def _service_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, ServiceError)
    if exc.body is not None:
        body, media_type = exc.body
        return Response(body, status_code=exc.status, media_type=media_type, headers=exc.headers)
    neg = codecs.negotiate_error(request.headers.get("content-type"), request.headers.get("accept"))
    body = codecs.encode(exc.document(), neg.encoding)
    return Response(body, status_code=exc.status, media_type=neg.media_type, headers=exc.headers)


async def _http_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    return error_response(request, exc.status_code, str(exc.detail), (), exc.headers)


async def _validation_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    errors = [
        {"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": e.get("type", "")}
        for e in exc.errors()[:MAX_ISSUES]
    ]
    return error_response(request, 422, "invalid request", errors)


async def _unexpected(request: Request, exc: Exception) -> Response:
    logger.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return error_response(request, 500, "internal server error")


def install_error_handlers(app: FastAPI) -> None:
    """Answer ServiceError, HTTP errors (404, 405), parameter validation and anything else."""
    app.add_exception_handler(ServiceError, _service_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(Exception, _unexpected)


__all__ = [
    "MAX_DETAIL_CHARS",
    "ServiceError",
    "error_document",
    "error_response",
    "install_error_handlers",
    "logger",
]
