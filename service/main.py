"""``serve()``: run the service under uvicorn (``riskmap serve`` and ``python -m service``)."""

from __future__ import annotations

import os
from typing import Any

from service import apply_thread_env
from service.settings import Settings


def uvicorn_options(settings: Settings) -> dict[str, Any]:
    """uvicorn's settings from ours: keep-alive, the connection limit, the lame duck and the
    graceful-shutdown bounds, and the guarded HTTP protocol (header and slow-reader timeouts,
    ``service.guard``)."""
    from service.guard import http_protocol

    return {
        "timeout_keep_alive": settings.keep_alive_s,
        "limit_concurrency": settings.max_connections,
        "timeout_lame_duck": settings.lame_duck_s,
        "timeout_graceful_shutdown": settings.graceful_shutdown_s,
        "http": http_protocol(),
    }


def serve(host: str | None = None, port: int | None = None, workers: int | None = None) -> int:
    """Run uvicorn with ``workers`` processes of ``service.app:create_app``; returns 0 on a
    clean stop. An argument left None takes its setting (``RISKMAP_HOST``, ``RISKMAP_PORT``,
    ``RISKMAP_WORKERS``; defaults 127.0.0.1, 8000, 1).

    The threads-per-session setting (``RISKMAP_THREADS``) is exported as ``OMP_NUM_THREADS``
    and friends first, so that every worker's numpy and onnxruntime start with it. Every other
    setting is read from ``RISKMAP_*`` variables by each worker. After SIGTERM uvicorn re-raises
    the signal once the requests in flight are answered (exit status -15 / 143: drained).
    """
    settings = Settings()
    host = settings.host if host is None else host
    port = settings.port if port is None else port
    workers = settings.workers if workers is None else workers
    os.environ["RISKMAP_THREADS"] = str(settings.threads)
    apply_thread_env(settings.threads)
    import uvicorn

    uvicorn.run(
        "service.app:create_app",
        factory=True,
        host=host,
        port=port,
        workers=workers,
        log_level="info",
        **uvicorn_options(settings),
    )
    return 0


def main() -> int:
    """``python -m service``: host, port and workers from ``RISKMAP_HOST/PORT/WORKERS``."""
    s = Settings()
    return serve(host=s.host, port=s.port, workers=s.workers)


__all__ = ["main", "serve", "uvicorn_options"]
