"""Dependencies of the routes, as ``Annotated`` aliases (the objects live on ``app.state``)."""

from __future__ import annotations

import secrets
from typing import Annotated, cast

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from service.errors import ServiceError
from service.metrics import ServiceMetrics
from service.pipeline import ConcurrencyLimiter
from service.runtime import PlanningRuntime
from service.settings import Settings

api_key_header = APIKeyHeader(name="X-API-Key", auto_error=False, scheme_name="ApiKey")
bearer = HTTPBearer(auto_error=False, scheme_name="Bearer")


async def get_settings(request: Request) -> Settings:
    return cast(Settings, request.app.state.settings)


async def get_runtime(request: Request) -> PlanningRuntime:
    return cast(PlanningRuntime, request.app.state.runtime)


async def get_limiter(request: Request) -> ConcurrencyLimiter:
    return cast(ConcurrencyLimiter, request.app.state.limiter)


async def get_metrics(request: Request) -> ServiceMetrics:
    return cast(ServiceMetrics, request.app.state.metrics)


SettingsDep = Annotated[Settings, Depends(get_settings)]
RuntimeDep = Annotated[PlanningRuntime, Depends(get_runtime)]
LimiterDep = Annotated[ConcurrencyLimiter, Depends(get_limiter)]
MetricsDep = Annotated[ServiceMetrics, Depends(get_metrics)]


async def require_api_key(
    settings: SettingsDep,
    api_key: Annotated[str | None, Security(api_key_header)],
    credentials: Annotated[HTTPAuthorizationCredentials | None, Security(bearer)],
) -> None:
    """401 unless the configured key (``RISKMAP_API_KEY``) comes as ``X-API-Key`` or as
    ``Authorization: Bearer``; nothing is required when no key is configured."""
    if settings.api_key is None:
        return
    expected = settings.api_key.get_secret_value().encode()
    offered = [api_key] if api_key else []
    if credentials is not None:
        offered.append(credentials.credentials)
    if not any(secrets.compare_digest(o.encode(), expected) for o in offered):
        raise ServiceError(
            401,
            "missing or wrong API key: send it as X-API-Key or Authorization: Bearer",
            headers={"WWW-Authenticate": 'Bearer realm="riskmap"'},
        )


ApiKeyDep = Depends(require_api_key)

__all__ = [
    "ApiKeyDep",
    "LimiterDep",
    "MetricsDep",
    "RuntimeDep",
    "SettingsDep",
    "require_api_key",
]
