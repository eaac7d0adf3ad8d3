"""The application factory: ``create_app(settings) -> FastAPI`` (uvicorn: ``--factory``).

Start-up (lifespan): load the model in a worker thread (a missing or bad model folder fails
start-up with its error: uvicorn exits non-zero), then warm up in the background: ``/healthz``
answers at once, ``/readyz`` answers 503 until the warm-up's real plans are done, and plan
requests meanwhile get 503 + Retry-After. A warm-up that fails makes ``/healthz`` fail too.
Shutdown (SIGTERM): ``service.lifecycle``.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import anyio.to_thread
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

import riskmap
from riskmap.contract import API_VERSION, PlanRequest
from service import lifecycle
from service.api.main import api_router
from service.errors import install_error_handlers, logger
from service.guard import BufferBudget
from service.metrics import PlanMetricsMiddleware, ServiceMetrics
from service.pipeline import ConcurrencyLimiter
from service.runtime import PlanningRuntime
from service.settings import Settings

DESCRIPTION = (
    "Real-time motion planning for automated vehicles (plan-v1). `POST /v1/plan` takes a "
    "plan-v1 request as JSON or msgpack and answers the plan in the same encoding unless "
    "`Accept` asks for the other. See docs/service.md."
)


def _configure_logging() -> None:
    """Let the service's own log lines reach stderr beside uvicorn's."""
    if not logger.handlers and not logging.getLogger().handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("%(levelname)s:     [service] %(message)s"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)


def _openapi(app: FastAPI) -> dict[str, Any]:
    """FastAPI's schema plus the PlanRequest schemas the raw-body plan route refers to."""
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(
        title=app.title,
        version=app.version,
        description=app.description,
        routes=app.routes,
    )
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    request_schema = PlanRequest.model_json_schema(ref_template="#/components/schemas/{model}")
    for name, sub in request_schema.pop("$defs", {}).items():
        components.setdefault(name, sub)
    components["PlanRequest"] = request_schema
    app.openapi_schema = schema
    return schema


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build one worker's application (settings from ``RISKMAP_*`` variables when None)."""
    settings = settings or Settings()
    _configure_logging()
    metrics = ServiceMetrics()
    runtime = PlanningRuntime(settings)
    limiter = ConcurrencyLimiter(settings.concurrency_limit, metrics, settings.budget_ms)
    metrics.bind(lambda: runtime.ready, lambda: runtime.estimator.plan_ms_per_unit)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        lifecycle.hook_signals()  # uvicorn's handlers are installed by now
        try:
            await anyio.to_thread.run_sync(runtime.load)
        except Exception as exc:
            logger.error("cannot start: %s", exc)
            raise
        assert runtime.model is not None
        metrics.model_info.info({**runtime.model.ref, "kind": runtime.model.kind})
        warm = asyncio.create_task(
            anyio.to_thread.run_sync(runtime.warm_up, abandon_on_cancel=True)
        )
        app.state.warmup_task = warm
        try:
            yield
        finally:
            warm.cancel()
            runtime.close()

    app = FastAPI(
        title="RiskMap planning service",
        version=riskmap.__version__,
        description=DESCRIPTION,
        lifespan=lifespan,
        summary=f"plan-{API_VERSION}",
    )
    app.state.settings = settings
    app.state.runtime = runtime
    app.state.limiter = limiter
    app.state.buffer_budget = BufferBudget(settings.max_buffered_bytes)
    app.state.metrics = metrics
    install_error_handlers(app)
    app.add_middleware(PlanMetricsMiddleware, metrics=metrics)
    app.include_router(api_router)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app


__all__ = ["create_app"]
