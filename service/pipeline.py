"""The HTTP side of one plan request: negotiation, body limits, load shedding, the thread hop.

Order of the checks (cheap first): 415 unsupported Content-Type -> 413 by Content-Length ->
503 warming up, or overloaded already (every slot taken: shed before a byte of the body is
read) -> the body, read within ``body_timeout_s`` (408) and ``max_body_bytes`` (413 while
streaming), the worker's bodies in reading within ``max_buffered_bytes`` (503) -> 503
overloaded (a plan slot is taken only once the whole body has arrived, so that slow clients
never hold one) -> (in a worker thread) 400 malformed -> 422 invalid -> plan.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

import anyio
import anyio.to_thread
from starlette.requests import ClientDisconnect, Request
from starlette.responses import Response

from service import codecs
from service.errors import ServiceError, logger
from service.guard import BufferBudget
from service.metrics import ServiceMetrics
from service.runtime import PlanningRuntime

SERVER_TIMING_ORDER: tuple[str, ...] = (
    "decode",
    "context",
    "inference",
    "planning",
    "encode",
    "total",
)


GROW_BELOW = 0.7  # a plan within this fraction of the budget lets one more in flight


class ConcurrencyLimiter:
    """A non-blocking per-worker limit on plans in flight: a request over it is shed at once.

    The limit adapts between 1 and ``limit`` (the setting) so that the plans admitted keep the
    real-time budget: plans in one worker share its GIL, so each one admitted beyond what the
    core can finish in time stretches every other. After each plan, one whose ``total`` passed
    ``budget_ms`` (the service's budget, never a request's own ``deadline_ms``, so that a client
    cannot shrink it) lowers the allowed count by a quarter, one that finished with room to
    spare (within ``GROW_BELOW`` of the budget) raises it by ``1 / allowed`` (about one more
    slot per ``allowed`` such plans): additive increase, multiplicative decrease. Plans between
    the two leave it as it is (the deadline estimate sizes plans to fill 90 % of the budget, so
    a worker busy with such plans stays where it is). Used from the event loop only (one per
    worker), so plain numbers suffice.
    """

    def __init__(
        self,
        limit: int,
        metrics: ServiceMetrics | None = None,
        budget_ms: float | None = None,
    ) -> None:
        self.limit = limit
        self.budget_ms = budget_ms
        self.allowed = float(limit)
        self.in_flight = 0
        self._metrics = metrics
        self._publish()

    @property
    def current(self) -> int:
        """Plans allowed in flight now (at least 1)."""
        return max(1, int(self.allowed))

    def record(self, total_ms: float) -> None:
        """Adapt the allowed count to one answered plan's total time."""
        if self.budget_ms is None:
            return
        if total_ms > self.budget_ms:
            self.allowed = max(1.0, self.allowed * 0.75)
        elif total_ms <= GROW_BELOW * self.budget_ms:
            self.allowed = min(float(self.limit), self.allowed + 1.0 / max(self.allowed, 1.0))
        self._publish()

    def _publish(self) -> None:
        if self._metrics is not None:
            self._metrics.concurrency_allowed.set(self.current)

    @contextmanager
    def slot(self) -> Iterator[bool]:
        """Yields True with a slot held, False (holding nothing) where none is free."""
        if self.in_flight >= self.current:
            yield False
            return
        self.in_flight += 1
        if self._metrics is not None:
            self._metrics.in_flight.inc()
        try:
            yield True
        finally:
            self.in_flight -= 1
            if self._metrics is not None:
                self._metrics.in_flight.dec()


def _overloaded(limiter: ConcurrencyLimiter) -> str:
    return f"overloaded: {limiter.in_flight} plans already in flight on this worker"


def check_content_length(request: Request, limit: int) -> None:
    """413 from the declared Content-Length, before a byte of the body is read."""
    declared = request.headers.get("content-length")
    if declared is None:
        return
    try:
        size = int(declared)
    except ValueError:
        raise ServiceError(400, f"invalid Content-Length {declared!r}") from None
    if size > limit:
        raise ServiceError(413, f"request body of {size} bytes is over the limit of {limit} bytes")


CLOSE = {"Connection": "close"}  # the rest of an unread body must not be parsed as a request


async def read_body(
    request: Request,
    limit: int,
    timeout_s: float = 3600.0,
    budget: BufferBudget | None = None,
    retry_after_s: int = 1,
) -> bytes:
    """The body, read chunk by chunk within ``timeout_s`` (else 408); stops with 413 as soon as
    it passes ``limit`` bytes (chunked bodies without Content-Length included), and with 503
    where the worker's ``budget`` of buffered bytes has no room for the next chunk."""
    chunks: list[bytes] = []
    size = 0
    try:
        with anyio.fail_after(timeout_s):
            async for chunk in request.stream():
                size += len(chunk)
                if size > limit:
                    raise ServiceError(
                        413,
                        f"request body is over the limit of {limit} bytes (stopped reading)",
                        headers=CLOSE,
                    )
                if budget is not None and not budget.take(len(chunk)):
                    size -= len(chunk)
                    raise ServiceError(
                        503,
                        f"busy: this worker holds {budget.held} bytes of request bodies being read",
                        headers={"Retry-After": str(retry_after_s), **CLOSE},
                    )
                chunks.append(chunk)
    except TimeoutError:
        raise ServiceError(
            408,
            f"the request body did not arrive within {timeout_s:g} s ({size} bytes received)",
            headers=CLOSE,
        ) from None
    except ClientDisconnect:
        raise ServiceError(400, "the client disconnected before sending the whole body") from None
    finally:
        if budget is not None:
            budget.give(size)
    return b"".join(chunks)


def server_timing(timing_ms: dict[str, float]) -> str:
    """The ``Server-Timing`` header value of a plan's stages (milliseconds)."""
    return ", ".join(f"{k};dur={timing_ms.get(k, 0.0):.3f}" for k in SERVER_TIMING_ORDER)


async def handle_plan(
    request: Request,
    runtime: PlanningRuntime,
    limiter: ConcurrencyLimiter,
    metrics: ServiceMetrics,
) -> Response:
    """Answer one ``POST /v1/plan``; raises :class:`ServiceError` for every error answer."""
    t_start = time.perf_counter()
    settings = runtime.settings
    try:
        req_neg = codecs.request_encoding(request.headers.get("content-type"))
    except codecs.UnsupportedMediaTypeError as exc:
        raise ServiceError(415, str(exc)) from None
    resp_neg = codecs.negotiate(request.headers.get("accept"), req_neg)
    check_content_length(request, settings.max_body_bytes)
    retry = {"Retry-After": str(settings.retry_after_s)}
    if not runtime.ready:
        raise ServiceError(503, "the service is warming up", headers=retry)
    if limiter.in_flight >= limiter.current:  # full already: shed without reading the body
        metrics.shed.inc()
        raise ServiceError(503, _overloaded(limiter), headers=retry)
    raw = await read_body(
        request,
        settings.max_body_bytes,
        settings.body_timeout_s,
        request.app.state.buffer_budget,
        settings.retry_after_s,
    )
    with limiter.slot() as acquired:
        if not acquired:
            metrics.shed.inc()
            raise ServiceError(503, _overloaded(limiter), headers=retry)
        try:
            outcome = await anyio.to_thread.run_sync(
                runtime.process, raw, req_neg, resp_neg, t_start
            )
        except ServiceError:
            raise
        except Exception:
            logger.exception("planning failed")
            raise ServiceError(
                500, "internal error while planning; the request was dropped"
            ) from None
    limiter.record(outcome.timing_ms["total"])
    metrics.observe_stages(outcome.timing_ms)
    metrics.observe_samples(outcome.requested_samples, outcome.samples)
    metrics.status.labels(outcome.status).inc()
    for reason in outcome.degraded:
        metrics.degraded.labels(reason).inc()
    if outcome.over_budget:
        metrics.over_budget.inc()
    return Response(
        outcome.body,
        media_type=outcome.media_type,
        headers={"Server-Timing": server_timing(outcome.timing_ms)},
    )


__all__ = [
    "ConcurrencyLimiter",
    "check_content_length",
    "handle_plan",
    "read_body",
    "server_timing",
]
