"""The client's side of the wire: request bodies (JSON or msgpack), response bodies by media
type, the plan-v1 request document from a dict or a PlanRequest, ``Retry-After``, and the
typed error of a failed answer.
"""

from __future__ import annotations

import email.utils
from collections.abc import Mapping
from datetime import UTC, datetime
from typing import Any

import httpx
import msgpack
import numpy as np
import orjson

from clients.results import (
    FieldError,
    PlanError,
    error_for_status,
)
from riskmap.contract import PlanRequest

DEFAULT_URL = "http://127.0.0.1:8000"
PLAN_PATH = "/v1/plan"
ENCODINGS: tuple[str, ...] = ("json", "msgpack")
MEDIA_TYPES: dict[str, str] = {"json": "application/json", "msgpack": "application/msgpack"}


# ---------------------------------------------------------------------------------------------
# Encoding
# ---------------------------------------------------------------------------------------------
def _msgpack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot serialise {type(obj).__name__} to msgpack")


def encode_body(doc: Any, encoding: str) -> bytes:
    """The request body in ``encoding`` (numpy arrays and scalars become lists and numbers;
    floats travel as float64 in both encodings)."""
    if encoding == "json":
        return orjson.dumps(doc, option=orjson.OPT_SERIALIZE_NUMPY)
    if encoding == "msgpack":
        return msgpack.packb(doc, use_bin_type=True, default=_msgpack_default)
    raise ValueError(f"encoding must be one of {ENCODINGS}, got {encoding!r}")


def decode_body(content: bytes, content_type: str | None) -> Any:
    """Decode a response body by its Content-Type (msgpack where it names msgpack, else JSON)."""
    if "msgpack" in (content_type or "").lower():
        return msgpack.unpackb(content, raw=False, strict_map_key=False)
    return orjson.loads(content)


def build_document(
    request: Mapping[str, Any] | PlanRequest,
    *,
    return_: str | None = None,
    num_samples: int | None = None,
    output_frame: str | None = None,
    deadline_ms: float | None = None,
    request_id: str | None = None,
) -> dict[str, Any]:
    """The plan-v1 document to send: ``request`` (a dict, not modified, or a
    :class:`~riskmap.contract.PlanRequest`) with the given ``options`` and ``request_id``
    overriding its own. A dict is sent as it is otherwise (the service validates it, so a bad
    document comes back as a 422 with the location of every bad field)."""
    if isinstance(request, PlanRequest):
        doc = request.model_dump(mode="json", by_alias=True, exclude_none=True)
    elif isinstance(request, Mapping):
        doc = dict(request)
    else:
        raise TypeError(f"request must be a dict or a PlanRequest, got {type(request).__name__}")
    overrides = {
        "return": return_,
        "num_samples": num_samples,
        "output_frame": output_frame,
        "deadline_ms": deadline_ms,
    }
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if overrides:
        options = doc.get("options") or {}
        if not isinstance(options, Mapping):
            raise TypeError(f"request options must be an object, got {type(options).__name__}")
        doc["options"] = {**options, **overrides}
    if request_id is not None:
        doc["request_id"] = request_id
    return doc


def parse_retry_after(value: str | None, now: datetime | None = None) -> float | None:
    """Seconds from a ``Retry-After`` header: delta-seconds or an HTTP date (None if absent or
    unreadable; a date in the past gives 0)."""
    if value is None:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    return max(0.0, (when - (now or datetime.now(UTC))).total_seconds())


def error_from_response(resp: httpx.Response, attempts: int, request_id: str | None) -> PlanError:
    """The typed error of a 4xx/5xx answer, with the contract's body where it has one."""
    try:
        body = decode_body(resp.content, resp.headers.get("content-type"))
    except Exception:
        body = None
    if isinstance(body, Mapping) and "detail" in body:
        detail = str(body["detail"])
        errors = [
            FieldError(tuple(e.get("loc") or ()), str(e.get("msg", "")), str(e.get("type", "")))
            for e in body.get("errors") or []
            if isinstance(e, Mapping)
        ]
        doc = dict(body)
    else:
        detail = resp.text[:500].strip() or resp.reason_phrase or f"HTTP {resp.status_code}"
        errors, doc = [], {"detail": detail, "errors": []}
    cls = error_for_status(resp.status_code)
    return cls(
        resp.status_code,
        detail,
        errors,
        retry_after=parse_retry_after(resp.headers.get("retry-after")),
        headers=dict(resp.headers),
        body=doc,
        attempts=attempts,
        request_id=request_id,
    )
