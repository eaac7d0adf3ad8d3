"""``GET /healthz`` (the process serves and can become ready) and ``GET /readyz`` (the model is
loaded and warm, and the worker is not shutting down)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service import lifecycle
from service.api.deps import RuntimeDep, SettingsDep

router = APIRouter(tags=["health"])


@router.get(
    "/healthz",
    summary="Liveness: 200 while the process serves; 503 once the warm-up failed",
    responses={503: {"description": "The warm-up failed: restart the process."}},
)
async def healthz(runtime: RuntimeDep) -> Any:
    if runtime.alive:
        return {"status": "alive"}
    return JSONResponse(
        {"detail": f"warm-up failed: {runtime.warmup_error}", "errors": []}, status_code=503
    )


@router.get(
    "/readyz",
    summary="Readiness: 503 until the model is loaded and warmed up, then 200 (503 again once "
    "the worker is shutting down)",
    responses={503: {"description": "Not ready yet, the warm-up failed, or shutting down."}},
)
async def readyz(runtime: RuntimeDep, settings: SettingsDep) -> Any:
    shutting = lifecycle.shutting_down()
    if runtime.ready and runtime.model is not None and not shutting:
        return {"status": "ready", "model": runtime.model.ref}
    if shutting:
        detail = "shutting down"
    elif runtime.warmup_error is None:
        detail = "warming up"
    else:
        detail = f"warm-up failed: {runtime.warmup_error}"
    return JSONResponse(
        {"detail": detail, "errors": []},
        status_code=503,
        headers={"Retry-After": str(settings.retry_after_s)},
    )
