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
import random
import time
from collections.abc import Callable, Mapping
from typing import Any, Literal

import httpx

from clients.encoding import (
    DEFAULT_URL,
    ENCODINGS,
    MEDIA_TYPES,
    PLAN_PATH,
    build_document,
    decode_body,
    encode_body,
    error_from_response,
    parse_retry_after,
)
from clients.results import (
    PlanAnswer,
    PlanClientError,
    PlanConnectionError,
    PlanResponseError,
    ReadyStatus,
)
from clients.retry import (
    RETRY_STATUSES,
    Attempts,
    RetryEvent,
    RetryPolicy,
)
from riskmap.contract import ModelInfo, PlanRequest

Encoding = Literal["json", "msgpack"]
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
    ) -> Attempts:
        return Attempts(
            self._policy(retries),
            self._rng,
            self.on_retry,
            method,
            path,
            request_id,
            retry_statuses,
        )

    @staticmethod
    def _plan_result(resp: httpx.Response, state: Attempts) -> PlanAnswer:
        latency_ms, elapsed_ms = state.ms()
        if resp.status_code != 200:
            raise error_from_response(resp, state.attempts, state.request_id)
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
            return PlanAnswer.from_document(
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
    def _json(resp: httpx.Response, state: Attempts) -> dict[str, Any]:
        if resp.status_code != 200:
            raise error_from_response(resp, state.attempts, None)
        try:
            doc = decode_body(resp.content, resp.headers.get("content-type"))
        except Exception as exc:
            raise PlanResponseError(f"undecodable answer: {exc}", attempts=state.attempts) from None
        if not isinstance(doc, dict):
            raise PlanResponseError("the answer is not an object", attempts=state.attempts)
        return doc

    @staticmethod
    def _ready(resp: httpx.Response, state: Attempts) -> ReadyStatus:
        if resp.status_code not in (200, 503):
            raise error_from_response(resp, state.attempts, None)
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
        state: Attempts,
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
    ) -> PlanAnswer:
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
            :class:`PlanAnswer`: ``trajectory`` (30, 6); for ``summary``/``full``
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
        state: Attempts,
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
    ) -> PlanAnswer:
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
