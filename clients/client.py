"""The plan-v1 client: :class:`PlanClient` (sync, ``httpx.Client``) and :class:`AsyncPlanClient`
(asyncio, ``httpx.AsyncClient``), one API.

Needs only the ``client`` extra (httpx, msgpack) and the core (numpy, pydantic, orjson); never
torch, onnxruntime, fastapi or the service package.

Retries (both clients, per call overridable): a 503 answer (warming up or shedding load) and a
transport failure (connection refused or reset, timeouts, a dropped connection) are retried up to
``retries`` times. The wait before retry ``i`` (0-based) is ``min(backoff_max, backoff * 2**i)``
times a jitter factor drawn uniformly from [0.5, 1]; after a 503 with ``Retry-After`` it is at
least the header's seconds, capped at ``retry_after_cap``, plus up to ``backoff`` of jitter so
that shed clients do not come back in lock-step. Planning is a pure function of the request, so
re-sending a plan after a read timeout is safe. A 4xx is never retried; nor is a 500 (a bug, not
a transient state). When the retries run out, the last 503 raises
:class:`~clients.results.ServiceUnavailableError` and the last transport failure
:class:`~clients.results.PlanConnectionError` (or :class:`~clients.results.PlanTimeoutError`),
each with ``attempts``.

Example::

    from clients import PlanClient

    with PlanClient("http://127.0.0.1:8000", encoding="msgpack") as client:
        result = client.plan(request_dict, return_="full")
        result.trajectory          # (30, 6) [t, x, y, yaw, v, a]
        result.samples.point_risk  # (S, 30)
"""

from __future__ import annotations

import asyncio
import email.utils
import random
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, Literal

import httpx
import msgpack
import numpy as np
import orjson

from clients.results import (
    FieldError,
    PlanClientError,
    PlanConnectionError,
    PlanError,
    PlanResponseError,
    PlanResult,
    PlanTimeoutError,
    ReadyStatus,
    error_for_status,
)
from riskmap.contract import ModelInfo, PlanRequest

DEFAULT_URL = "http://127.0.0.1:8000"
PLAN_PATH = "/v1/plan"
Encoding = Literal["json", "msgpack"]
ENCODINGS: tuple[str, ...] = ("json", "msgpack")
MEDIA_TYPES: dict[str, str] = {"json": "application/json", "msgpack": "application/msgpack"}
RETRY_STATUSES = frozenset({503})
# transport failures worth another try; anything else (an unsupported URL scheme, a local
# protocol error) is a bug of the caller and raised at once
RETRYABLE_ERRORS: tuple[type[Exception], ...] = (
    httpx.TimeoutException,
    httpx.NetworkError,
    httpx.RemoteProtocolError,
)

__all__ = [
    "DEFAULT_URL",
    "ENCODINGS",
    "AsyncPlanClient",
    "PlanClient",
    "RetryEvent",
    "RetryPolicy",
    "build_document",
    "decode_body",
    "encode_body",
    "parse_retry_after",
]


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


def _error_from_response(resp: httpx.Response, attempts: int, request_id: str | None) -> PlanError:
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


# ---------------------------------------------------------------------------------------------
# Retries
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RetryPolicy:
    """How a call retries (see the module docstring).

    Attributes:
        retries: retries after the first attempt (0: none); a call makes at most
            ``retries + 1`` attempts.
        backoff: s, the first back-off (doubling with every retry).
        backoff_max: s, the largest exponential back-off.
        retry_after_cap: s, the most a ``Retry-After`` header is honoured for.
    """

    retries: int = 3
    backoff: float = 0.05
    backoff_max: float = 2.0
    retry_after_cap: float = 5.0

    def __post_init__(self) -> None:
        if self.retries < 0 or self.backoff < 0 or self.backoff_max < 0:
            raise ValueError("retries, backoff and backoff_max must be >= 0")
        if self.retry_after_cap < 0:
            raise ValueError("retry_after_cap must be >= 0")

    def delay(self, retry: int, retry_after: float | None, rng: random.Random) -> float:
        """Seconds to wait before retry number ``retry`` (0-based)."""
        expo = min(self.backoff_max, self.backoff * 2.0**retry) * rng.uniform(0.5, 1.0)
        if retry_after is None:
            return expo
        return max(expo, min(retry_after, self.retry_after_cap) + rng.uniform(0.0, self.backoff))


@dataclass(frozen=True)
class RetryEvent:
    """Passed to ``on_retry`` before each back-off wait.

    Attributes:
        attempt: the attempt that failed (1-based).
        delay_s: the wait before the next attempt, s.
        reason: ``"503"`` or the transport error's class name (``ConnectError``, ``ReadTimeout``).
        status: the HTTP status (503) or None for a transport failure.
        retry_after: the ``Retry-After`` seconds of a 503 (None where absent).
        method, path: the call.
    """

    attempt: int
    delay_s: float
    reason: str
    status: int | None
    retry_after: float | None
    method: str
    path: str


class _Attempts:
    """The retry bookkeeping of one call, shared by the sync and async loops."""

    def __init__(
        self,
        policy: RetryPolicy,
        rng: random.Random,
        on_retry: Callable[[RetryEvent], None] | None,
        method: str,
        path: str,
        request_id: str | None,
        retry_statuses: frozenset[int],
    ) -> None:
        self.policy = policy
        self.rng = rng
        self.on_retry = on_retry
        self.method = method
        self.path = path
        self.request_id = request_id
        self.retry_statuses = retry_statuses
        self.attempts = 0
        self.t_call = time.perf_counter()
        self.t_attempt = self.t_call

    def start(self) -> None:
        self.attempts += 1
        self.t_attempt = time.perf_counter()

    def _retry(self, reason: str, status: int | None, retry_after: float | None) -> float:
        delay = self.policy.delay(self.attempts - 1, retry_after, self.rng)
        if self.on_retry is not None:
            self.on_retry(
                RetryEvent(
                    self.attempts, delay, reason, status, retry_after, self.method, self.path
                )
            )
        return delay

    def failed(self, exc: Exception) -> float:
        """A transport failure: the wait before retrying, or raise the typed error."""
        retryable = isinstance(exc, RETRYABLE_ERRORS)
        if not retryable or self.attempts > self.policy.retries:
            cls = (
                PlanTimeoutError if isinstance(exc, httpx.TimeoutException) else PlanConnectionError
            )
            what = f"{self.method} {self.path}"
            tries = f" after {self.attempts} attempts" if self.attempts > 1 else ""
            raise cls(
                f"{what} failed{tries}: {type(exc).__name__}: {exc}",
                attempts=self.attempts,
                request_id=self.request_id,
            ) from exc
        return self._retry(type(exc).__name__, None, None)

    def answered(self, resp: httpx.Response) -> float | None:
        """An answer: None to return it, or the wait before retrying it (a 503)."""
        if resp.status_code in self.retry_statuses and self.attempts <= self.policy.retries:
            ra = parse_retry_after(resp.headers.get("retry-after"))
            return self._retry(str(resp.status_code), resp.status_code, ra)
        return None

    def ms(self) -> tuple[float, float]:
        """(latency of the last attempt, elapsed since the call began), ms."""
        now = time.perf_counter()
        return (now - self.t_attempt) * 1e3, (now - self.t_call) * 1e3


# ---------------------------------------------------------------------------------------------
# Clients
# ---------------------------------------------------------------------------------------------
class _Base:
    """Configuration and request/answer handling common to both clients."""

    def __init__(
        self,
        base_url: str,
        encoding: str,
        timeout: float | httpx.Timeout | None,
        retries: int,
        backoff: float,
        backoff_max: float,
        retry_after_cap: float,
        api_key: str | None,
        headers: Mapping[str, str] | None,
        on_retry: Callable[[RetryEvent], None] | None,
        seed: int | None,
    ) -> None:
        if encoding not in ENCODINGS:
            raise ValueError(f"encoding must be one of {ENCODINGS}, got {encoding!r}")
        self.base_url = base_url.rstrip("/")
        self.encoding = encoding
        self.timeout = timeout
        self.policy = RetryPolicy(retries, backoff, backoff_max, retry_after_cap)
        self.on_retry = on_retry
        self._rng = random.Random(seed)
        self._headers = {"user-agent": "riskmap-client/plan-v1", **(headers or {})}
        if api_key:
            self._headers["x-api-key"] = api_key

    def _policy(self, retries: int | None) -> RetryPolicy:
        if retries is None:
            return self.policy
        return RetryPolicy(
            retries, self.policy.backoff, self.policy.backoff_max, self.policy.retry_after_cap
        )

    def _plan_call(
        self, request: Mapping[str, Any] | PlanRequest, options: dict[str, Any]
    ) -> tuple[bytes, dict[str, str], str | None]:
        doc = build_document(request, **options)
        media = MEDIA_TYPES[self.encoding]
        headers = {"content-type": media, "accept": media}
        rid = doc.get("request_id")
        return encode_body(doc, self.encoding), headers, rid if isinstance(rid, str) else None

    def _attempts(
        self,
        method: str,
        path: str,
        retries: int | None,
        request_id: str | None = None,
        retry_statuses: frozenset[int] = RETRY_STATUSES,
    ) -> _Attempts:
        return _Attempts(
            self._policy(retries),
            self._rng,
            self.on_retry,
            method,
            path,
            request_id,
            retry_statuses,
        )

    @staticmethod
    def _plan_result(resp: httpx.Response, state: _Attempts) -> PlanResult:
        latency_ms, elapsed_ms = state.ms()
        if resp.status_code != 200:
            raise _error_from_response(resp, state.attempts, state.request_id)
        ct = resp.headers.get("content-type", "")
        try:
            doc = decode_body(resp.content, ct)
        except Exception as exc:
            raise PlanResponseError(
                f"undecodable plan response ({ct or 'no Content-Type'}): {exc}",
                attempts=state.attempts,
                request_id=state.request_id,
            ) from None
        try:
            return PlanResult.from_document(
                doc,
                attempts=state.attempts,
                latency_ms=latency_ms,
                elapsed_ms=elapsed_ms,
                encoding="msgpack" if "msgpack" in ct else "json",
                server_timing=resp.headers.get("server-timing"),
            )
        except PlanResponseError as exc:
            exc.attempts, exc.request_id = state.attempts, state.request_id
            raise

    @staticmethod
    def _json(resp: httpx.Response, state: _Attempts) -> dict[str, Any]:
        if resp.status_code != 200:
            raise _error_from_response(resp, state.attempts, None)
        try:
            doc = decode_body(resp.content, resp.headers.get("content-type"))
        except Exception as exc:
            raise PlanResponseError(f"undecodable answer: {exc}", attempts=state.attempts) from None
        if not isinstance(doc, dict):
            raise PlanResponseError("the answer is not an object", attempts=state.attempts)
        return doc

    @staticmethod
    def _ready(resp: httpx.Response, state: _Attempts) -> ReadyStatus:
        if resp.status_code not in (200, 503):
            raise _error_from_response(resp, state.attempts, None)
        try:
            doc = resp.json()
        except ValueError:
            doc = {}
        model = doc.get("model") if isinstance(doc, dict) else None
        return ReadyStatus(
            ready=resp.status_code == 200,
            status_code=resp.status_code,
            detail=None if resp.status_code == 200 else str(doc.get("detail", resp.text)),
            model=ModelInfo.model_validate(model) if isinstance(model, dict) else None,
            retry_after=parse_retry_after(resp.headers.get("retry-after")),
        )


class PlanClient(_Base):
    """Synchronous plan-v1 client over one ``httpx.Client`` (keep-alive connections).

    Args:
        base_url: the service, e.g. ``http://127.0.0.1:8000`` (the default, loopback).
        encoding: ``msgpack`` (default; smaller bodies) or ``json``; the answer is asked for in
            the same encoding.
        timeout: seconds per attempt (connect, write, read, pool), or an ``httpx.Timeout``.
        retries: retries after the first attempt on 503 and transport failures (0: none).
        backoff, backoff_max: s, the exponential back-off (first wait, largest wait).
        retry_after_cap: s, the most a 503's ``Retry-After`` is honoured for.
        api_key: sent as ``X-API-Key`` where the service requires one.
        headers: extra headers sent with every request.
        on_retry: called with a :class:`RetryEvent` before each back-off wait.
        seed: seed of the jitter (None: random).
        transport: an ``httpx`` transport (tests: ``httpx.MockTransport``).
        max_connections: the connection pool's size (httpx's default 100 where None).
    """

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        *,
        encoding: Encoding = "msgpack",
        timeout: float | httpx.Timeout | None = 10.0,
        retries: int = 3,
        backoff: float = 0.05,
        backoff_max: float = 2.0,
        retry_after_cap: float = 5.0,
        api_key: str | None = None,
        headers: Mapping[str, str] | None = None,
        on_retry: Callable[[RetryEvent], None] | None = None,
        seed: int | None = None,
        transport: httpx.BaseTransport | None = None,
        max_connections: int | None = None,
    ) -> None:
        super().__init__(
            base_url,
            encoding,
            timeout,
            retries,
            backoff,
            backoff_max,
            retry_after_cap,
            api_key,
            headers,
            on_retry,
            seed,
        )
        limits = httpx.Limits(max_connections=max_connections or 100)
        self._http = httpx.Client(
            base_url=self.base_url,
            timeout=timeout,
            headers=self._headers,
            transport=transport,
            limits=limits,
        )

    def __enter__(self) -> PlanClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    def _send(
        self,
        state: _Attempts,
        content: bytes | None = None,
        headers: dict[str, str] | None = None,
        timeout: float | httpx.Timeout | Literal["default"] | None = "default",
    ) -> httpx.Response:
        kw: dict[str, Any] = {} if timeout == "default" else {"timeout": timeout}
        while True:
            state.start()
            try:
                resp = self._http.request(
                    state.method, state.path, content=content, headers=headers, **kw
                )
            except httpx.HTTPError as exc:
                time.sleep(state.failed(exc))
                continue
            delay = state.answered(resp)
            if delay is None:
                return resp
            time.sleep(delay)

    def plan(
        self,
        request: Mapping[str, Any] | PlanRequest,
        *,
        return_: Literal["trajectory", "summary", "full"] | None = None,
        num_samples: int | None = None,
        output_frame: Literal["map", "ego"] | None = None,
        deadline_ms: float | None = None,
        request_id: str | None = None,
        retries: int | None = None,
        timeout: float | httpx.Timeout | Literal["default"] | None = "default",
        path: str = PLAN_PATH,
    ) -> PlanResult:
        """``POST /v1/plan`` one request and return the parsed plan.

        Args:
            request: a plan-v1 document (dict; not modified) or a ``PlanRequest``.
            return_, num_samples, output_frame, deadline_ms: override ``options`` (``return_``
                is the contract's ``options.return``: ``trajectory``, ``summary``, ``full``).
            request_id: overrides the document's ``request_id``.
            retries: this call's retries (the client's where None).
            timeout: this call's timeout (the client's by default).
            path: ``/v1/plan`` (or its alias ``/plan``).

        Returns:
            :class:`PlanResult`: ``trajectory`` (30, 6); for ``summary``/``full``
            ``samples`` with (S,) arrays; for ``full`` also ``points`` (S, 30, 2) and
            ``point_risk`` (S, 30).

        Raises:
            PlanError: a 4xx/5xx answer (its subclass by status: ``InvalidRequestError`` for
                422 with ``errors``, ``ServiceUnavailableError`` for 503 once retries are
                spent, ...).
            PlanConnectionError, PlanTimeoutError: the service could not be reached.
            PlanResponseError: a 200 that is not a plan-v1 response.
        """
        opts = {
            "return_": return_,
            "num_samples": num_samples,
            "output_frame": output_frame,
            "deadline_ms": deadline_ms,
            "request_id": request_id,
        }
        body, headers, rid = self._plan_call(request, opts)
        state = self._attempts("POST", path, retries, rid)
        resp = self._send(state, body, headers, timeout)
        return self._plan_result(resp, state)

    def health(self, *, retries: int | None = None) -> dict[str, Any]:
        """``GET /healthz``: ``{"status": "alive"}`` while the process serves."""
        state = self._attempts("GET", "/healthz", retries)
        return self._json(self._send(state, headers={"accept": "application/json"}), state)

    def ready(self, *, retries: int | None = None) -> ReadyStatus:
        """``GET /readyz``: whether the model is loaded and warm (a 503 is an answer here, not
        retried; transport failures are)."""
        state = self._attempts("GET", "/readyz", retries, retry_statuses=frozenset())
        return self._ready(self._send(state, headers={"accept": "application/json"}), state)

    def wait_ready(self, timeout: float = 30.0, interval: float = 0.2) -> ReadyStatus:
        """Poll ``/readyz`` until ready; raises :class:`PlanClientError` after ``timeout`` s (or
        at once where the warm-up failed)."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                status = self.ready(retries=0)
            except PlanConnectionError:
                status = None
            if status is not None and status.ready:
                return status
            if status is not None and "failed" in (status.detail or ""):
                raise PlanClientError(f"the service is not ready: {status.detail}")
            if time.monotonic() >= deadline:
                why = "unreachable" if status is None else status.detail
                raise PlanClientError(f"the service is not ready after {timeout} s: {why}")
            time.sleep(interval)

    def model(self, *, retries: int | None = None) -> dict[str, Any]:
        """``GET /v1/model``: the model's name, version, sha256, kind, cost parameters, limits."""
        state = self._attempts("GET", "/v1/model", retries)
        return self._json(self._send(state, headers={"accept": "application/json"}), state)


class AsyncPlanClient(_Base):
    """The asyncio twin of :class:`PlanClient` (same arguments, ``await`` every call; one
    ``httpx.AsyncClient``, so many plans may be in flight at once)."""

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        *,
        encoding: Encoding = "msgpack",
        timeout: float | httpx.Timeout | None = 10.0,
        retries: int = 3,
        backoff: float = 0.05,
        backoff_max: float = 2.0,
        retry_after_cap: float = 5.0,
        api_key: str | None = None,
        headers: Mapping[str, str] | None = None,
        on_retry: Callable[[RetryEvent], None] | None = None,
        seed: int | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
        max_connections: int | None = None,
    ) -> None:
        super().__init__(
            base_url,
            encoding,
            timeout,
            retries,
            backoff,
            backoff_max,
            retry_after_cap,
            api_key,
            headers,
            on_retry,
            seed,
        )
        limits = httpx.Limits(max_connections=max_connections or 100)
        self._http = httpx.AsyncClient(
            base_url=self.base_url,
            timeout=timeout,
            headers=self._headers,
            transport=transport,
            limits=limits,
        )

    async def __aenter__(self) -> AsyncPlanClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Close the connection pool."""
        await self._http.aclose()

    async def _send(
        self,
        state: _Attempts,
        content: bytes | None = None,
        headers: dict[str, str] | None = None,
        timeout: float | httpx.Timeout | Literal["default"] | None = "default",
    ) -> httpx.Response:
        kw: dict[str, Any] = {} if timeout == "default" else {"timeout": timeout}
        while True:
            state.start()
            try:
                resp = await self._http.request(
                    state.method, state.path, content=content, headers=headers, **kw
                )
            except httpx.HTTPError as exc:
                await asyncio.sleep(state.failed(exc))
                continue
            delay = state.answered(resp)
            if delay is None:
                return resp
            await asyncio.sleep(delay)

    async def plan(
        self,
        request: Mapping[str, Any] | PlanRequest,
        *,
        return_: Literal["trajectory", "summary", "full"] | None = None,
        num_samples: int | None = None,
        output_frame: Literal["map", "ego"] | None = None,
        deadline_ms: float | None = None,
        request_id: str | None = None,
        retries: int | None = None,
        timeout: float | httpx.Timeout | Literal["default"] | None = "default",
        path: str = PLAN_PATH,
    ) -> PlanResult:
        """``POST /v1/plan``; see :meth:`PlanClient.plan` (same arguments, results, errors)."""
        opts = {
            "return_": return_,
            "num_samples": num_samples,
            "output_frame": output_frame,
            "deadline_ms": deadline_ms,
            "request_id": request_id,
        }
        body, headers, rid = self._plan_call(request, opts)
        state = self._attempts("POST", path, retries, rid)
        resp = await self._send(state, body, headers, timeout)
        return self._plan_result(resp, state)

    async def health(self, *, retries: int | None = None) -> dict[str, Any]:
        """``GET /healthz``."""
        state = self._attempts("GET", "/healthz", retries)
        return self._json(await self._send(state, headers={"accept": "application/json"}), state)

    async def ready(self, *, retries: int | None = None) -> ReadyStatus:
        """``GET /readyz`` (a 503 is an answer here, not retried)."""
        state = self._attempts("GET", "/readyz", retries, retry_statuses=frozenset())
        return self._ready(await self._send(state, headers={"accept": "application/json"}), state)

    async def wait_ready(self, timeout: float = 30.0, interval: float = 0.2) -> ReadyStatus:
        """Poll ``/readyz`` until ready; see :meth:`PlanClient.wait_ready`."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                status: ReadyStatus | None = await self.ready(retries=0)
            except PlanConnectionError:
                status = None
            if status is not None and status.ready:
                return status
            if status is not None and "failed" in (status.detail or ""):
                raise PlanClientError(f"the service is not ready: {status.detail}")
            if time.monotonic() >= deadline:
                why = "unreachable" if status is None else status.detail
                raise PlanClientError(f"the service is not ready after {timeout} s: {why}")
            await asyncio.sleep(interval)

    async def model(self, *, retries: int | None = None) -> dict[str, Any]:
        """``GET /v1/model``."""
        state = self._attempts("GET", "/v1/model", retries)
        return self._json(await self._send(state, headers={"accept": "application/json"}), state)
