"""The service's settings: one pydantic-settings object, read from ``RISKMAP_*`` variables.

Every field is documented in ``docs/service.md`` (the settings table); keep the two in step.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from riskmap.context import ContextLimits
from riskmap.contract import MAX_POLYLINE_POINTS

REPO_ROOT = Path(__file__).resolve().parents[1]
MIB = 1024 * 1024


class Settings(BaseSettings):
    """Settings of one service process (each uvicorn worker reads its own copy)."""

    model_config = SettingsConfigDict(env_prefix="RISKMAP_", extra="ignore", frozen=True)

    host: str = Field(default="127.0.0.1", description="Interface to bind (python -m service).")
    port: int = Field(default=8000, ge=0, le=65535, description="TCP port (python -m service).")
    workers: int = Field(default=1, ge=1, le=64, description="uvicorn worker processes.")
    model: Literal["learned", "handset"] = Field(
        default="learned",
        description=(
            "learned: the model of model_dir (a missing or unreadable folder or manifest is a "
            "start-up error); handset: the hand-set cost and constant-velocity predictor."
        ),
    )
    model_dir: Path = Field(
        default=REPO_ROOT / "models" / "default",
        description="Folder with the manifest.json of the learned model (model=learned).",
    )
    threads: int = Field(
        default=1, ge=1, le=64, description="Threads per inference session and BLAS pool."
    )
    max_body_bytes: int = Field(default=8 * MIB, ge=1024, description="Largest request body.")
    max_agents: int = Field(default=128, ge=1, description="Agents kept (nearest first).")
    max_polylines: int = Field(default=256, ge=1, description="Map polylines kept (nearest).")
    max_points: int = Field(
        default=MAX_POLYLINE_POINTS,
        ge=2,
        le=MAX_POLYLINE_POINTS,
        description="Points allowed per polyline.",
    )
    concurrency_limit: int = Field(
        default=4, ge=1, le=256, description="Plans in flight per worker before shedding (503)."
    )
    budget_ms: float = Field(
        default=100.0, gt=0.0, le=10_000.0, description="Real-time budget per request, ms."
    )
    min_samples: int = Field(
        default=50, ge=10, le=2500, description="Floor of the sample count under a deadline."
    )
    warmup_runs: int = Field(default=3, ge=1, le=100, description="Plans run before ready.")
    retry_after_s: int = Field(default=1, ge=1, le=3600, description="Retry-After on 503, s.")
    body_timeout_s: float = Field(
        default=5.0, gt=0.0, le=600.0, description="Time to receive a whole body, else 408."
    )
    header_timeout_s: float = Field(
        default=5.0, gt=0.0, le=600.0, description="Time to receive a request's headers."
    )
    keep_alive_s: int = Field(
        default=5, ge=1, le=600, description="Idle keep-alive connections closed after, s."
    )
    max_connections: int = Field(
        default=64, ge=1, le=65536, description="Connections per worker before uvicorn's 503."
    )
    max_buffered_bytes: int = Field(
        default=64 * MIB, ge=1024, description="Request bytes a worker buffers at once (503)."
    )
    send_timeout_s: float = Field(
        default=10.0, gt=0.0, le=600.0, description="Time a client has to read an answer."
    )
    lame_duck_s: int = Field(
        default=0, ge=0, le=600, description="After SIGTERM: /readyz 503, still serving, s."
    )
    graceful_shutdown_s: int = Field(
        default=20, ge=1, le=600, description="Then: in-flight requests drained within, s."
    )
    api_key: SecretStr | None = Field(
        default=None, description="When set, /v1/* require X-API-Key or Authorization: Bearer."
    )

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_key_is_none(cls, value: object) -> object:
        return None if value in ("", None) else value

    @field_validator("model_dir", mode="after")
    @classmethod
    def _relative_to_repo(cls, value: Path) -> Path:
        return value if value.is_absolute() else REPO_ROOT / value

    @property
    def context_limits(self) -> ContextLimits:
        """The core's clipping limits built from these settings."""
        return ContextLimits(
            max_agents=self.max_agents,
            max_polylines=self.max_polylines,
            max_points=self.max_points,
        )


def get_settings() -> Settings:
    """A fresh ``Settings`` from the environment (each app keeps the one it was built with)."""
    return Settings()


__all__ = ["MIB", "REPO_ROOT", "Settings", "get_settings"]
