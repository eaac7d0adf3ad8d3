"""Prometheus metrics of one worker process, and the ASGI middleware that counts plan requests.

Each app owns its registry (so that several apps can live in one process, as in the tests);
``/metrics`` answers the figures of the worker that serves the scrape.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from riskmap import _kernels
from riskmap.contract import TIMING_KEYS

STAGES: tuple[str, ...] = TIMING_KEYS
# seconds: sub-millisecond stages (decode, encode) up to overruns of a 100 ms cycle
STAGE_BUCKETS: tuple[float, ...] = (
    0.0001,
    0.00025,
    0.0005,
    0.001,
    0.0025,
    0.005,
    0.0075,
    0.01,
    0.015,
    0.02,
    0.03,
    0.05,
    0.075,
    0.1,
    0.15,
    0.2,
    0.3,
    0.5,
    1.0,
    2.5,
)
# samples per plan: the lattice sizes of the contract (10 ... 2500) and what a deadline leaves
SAMPLE_BUCKETS: tuple[float, ...] = (10, 25, 50, 100, 150, 200, 300, 400, 600, 900, 1500, 2500)
DEGRADED_REASONS: tuple[str, ...] = ("deadline", "clipped")  # service/runtime.py's reasons
PLAN_PATHS = frozenset({"/v1/plan", "/plan"})
CONTENT_TYPE = CONTENT_TYPE_LATEST


class ServiceMetrics:
    """The service's metrics, in a registry of their own.

    Names: ``riskmap_plan_stage_seconds{stage}`` (histogram per stage of successful plans),
    ``riskmap_plan_requests_total{code,encoding}``, ``riskmap_plan_in_flight``,
    ``riskmap_plan_over_budget_total``, ``riskmap_plan_status_total{status}``,
    ``riskmap_plan_degraded_total{reason}``, ``riskmap_plan_shed_total``,
    ``riskmap_plan_samples{kind}`` (histogram of samples per successful plan: ``requested``,
    ``planned``),
    ``riskmap_planning_ms_per_sample``, ``riskmap_ready``, ``riskmap_model_info`` and
    ``riskmap_kernels_info{backend, reason}``.
    """

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.stage_seconds = Histogram(
            "riskmap_plan_stage_seconds",
            "Latency of each stage of a successful plan request, seconds.",
            ["stage"],
            buckets=STAGE_BUCKETS,
            registry=r,
        )
        self.requests = Counter(
            "riskmap_plan_requests",
            "Plan requests answered, by HTTP status code and request encoding.",
            ["code", "encoding"],
            registry=r,
        )
        self.answer_seconds = Histogram(
            "riskmap_plan_answer_seconds",
            "Time from a plan request reaching the app to its answer starting, by status code "
            "(sheds and errors included), seconds.",
            ["code"],
            buckets=STAGE_BUCKETS,
            registry=r,
        )
        self.in_flight = Gauge(
            "riskmap_plan_in_flight", "Plans being processed by this worker.", registry=r
        )
        self.concurrency_allowed = Gauge(
            "riskmap_plan_concurrency_allowed",
            "Plans this worker admits in flight now (adapted to the budget, at most "
            "concurrency_limit).",
            registry=r,
        )
        self.over_budget = Counter(
            "riskmap_plan_over_budget",
            "Plans whose total time exceeded their real-time budget (deadline_ms or budget_ms).",
            registry=r,
        )
        self.status = Counter(
            "riskmap_plan_status", "Successful plans by response status.", ["status"], registry=r
        )
        self.degraded = Counter(
            "riskmap_plan_degraded",
            "Degraded plans by reason (deadline: fewer samples; clipped: inputs clipped).",
            ["reason"],
            registry=r,
        )
        self.shed = Counter(
            "riskmap_plan_shed", "Plan requests shed with 503 (overload).", registry=r
        )
        self.samples = Histogram(
            "riskmap_plan_samples",
            "Samples per successful plan: requested (options.num_samples) and planned.",
            ["kind"],
            buckets=SAMPLE_BUCKETS,
            registry=r,
        )
        self.ms_per_sample = Gauge(
            "riskmap_planning_ms_per_sample",
            "Running estimate of planning milliseconds per sample unit (see docs/service.md).",
            registry=r,
        )
        self.ready = Gauge("riskmap_ready", "1 once the model is loaded and warm.", registry=r)
        self.model_info = Info("riskmap_model", "The model that plans.", registry=r)
        self.kernels_info = Info(
            "riskmap_kernels",
            "The planner's measurement kernels: c-avx2, c-scalar or numpy (the fallback).",
            registry=r,
        )
        k = _kernels.status()
        self.kernels_info.info({"backend": k["backend"], "reason": k["reason"]})
        for stage in STAGES:
            self.stage_seconds.labels(stage)
        for status in ("ok", "degraded", "fallback"):
            self.status.labels(status)
        for kind in ("requested", "planned"):
            self.samples.labels(kind)
        for reason in DEGRADED_REASONS:
            self.degraded.labels(reason)

    def bind(self, ready: Callable[[], bool], ms_per_sample: Callable[[], float]) -> None:
        """Read readiness and the sample-rate estimate from the runtime at scrape time."""
        self.ready.set_function(lambda: float(ready()))
        self.ms_per_sample.set_function(ms_per_sample)

    def observe_stages(self, timing_ms: dict[str, float]) -> None:
        for stage in STAGES:
            self.stage_seconds.labels(stage).observe(timing_ms.get(stage, 0.0) / 1e3)

    def observe_samples(self, requested: int, planned: int) -> None:
        self.samples.labels("requested").observe(requested)
        self.samples.labels("planned").observe(planned)

    def render(self) -> bytes:
        return generate_latest(self.registry)


def _encoding_label(content_type: bytes | None) -> str:
    if not content_type:
        return "none"
    mt = content_type.split(b";", 1)[0].strip().lower()
    if mt == b"application/json":
        return "json"
    if mt in (b"application/msgpack", b"application/x-msgpack"):
        return "msgpack"
    return "other"


class PlanMetricsMiddleware:
    """Counts every answer of the plan routes by status code and request encoding (pure ASGI)."""

    def __init__(self, app: ASGIApp, metrics: ServiceMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] not in PLAN_PATHS:
            await self.app(scope, receive, send)
            return
        content_type = next((v for k, v in scope["headers"] if k == b"content-type"), None)
        encoding = _encoding_label(content_type)
        code = 500
        t0 = time.perf_counter()

        async def send_wrapper(message: Message) -> None:
            nonlocal code
            if message["type"] == "http.response.start":
                code = int(message["status"])
                self.metrics.answer_seconds.labels(str(code)).observe(time.perf_counter() - t0)
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            self.metrics.requests.labels(str(code), encoding).inc()


__all__ = [
    "CONTENT_TYPE",
    "DEGRADED_REASONS",
    "PLAN_PATHS",
    "SAMPLE_BUCKETS",
    "STAGES",
    "STAGE_BUCKETS",
    "PlanMetricsMiddleware",
    "ServiceMetrics",
]
