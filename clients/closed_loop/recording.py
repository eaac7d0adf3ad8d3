"""Recording the closed loop for Foxglove (``riskmap-client sumo --record DIR`` / ``--live``).

Every episode gets one :class:`clients.recording.Recorder` (the replay's, reused as it is): an
MCAP file ``DIR/<kind>-<seed>-<driver>-<exact|lag>.mcap`` (:func:`recording_name`, the stem of
the episode's failure drawings) and/or a live Foxglove WebSocket server. Each 0.1 s step is one
cycle, logged at the episode's scene time: the SUMO time since the controlled steps began
(0.0, 0.1, ...; the times of the episode's events and failure drawings), so that Foxglove's
timeline scrubs the episode.

- The service driver: the request as sent (it asks for
  :data:`clients.recording.RECORD_OPTIONS` while recording: ``return: full``, the predictions,
  the map frame) and the service's answer, with the client's round trip; a plan that failed
  after the client's retries is recorded from its request with the error, as the replay does
  (the ego then follows the previous plan or brakes; the recording shows the scene only).
- SUMO's own driver (and the ``blind`` and ``halt`` checks) asks for no plan: each step records
  the scene only, from the request the service driver would have sent at that step (built for
  the recording, never sent); the plan channels carry empty messages and ``/plan/timings`` has
  ``status: "none"``.

``/plan/timings.extra`` carries ``step`` and, for the service driver, ``request_build_ms``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from clients.closed_loop.config import EpisodeConfig
from clients.closed_loop.report import percentile

if TYPE_CHECKING:
    from clients.closed_loop.drivers import Driver
    from clients.recording import Recorder


def recording_name(cfg: EpisodeConfig) -> str:
    """The file name of ``cfg``'s recording: ``<kind>-<seed:05d>-<driver>-<exact|lag>.mcap``."""
    lag = "lag" if cfg.lagged else "exact"
    return f"{cfg.kind}-{cfg.seed:05d}-{cfg.driver}-{lag}.mcap"


def recording_path(cfg: EpisodeConfig) -> Path | None:
    """Where ``cfg``'s episode is recorded (None: no file asked for)."""
    return None if cfg.record is None else Path(cfg.record) / recording_name(cfg)


class EpisodeRecorder:
    """One episode's :class:`~clients.recording.Recorder` and the per-step glue.

    Args:
        cfg: the episode (``record``, ``live``, ``live_host``, ``live_port``).
        metadata: the file's ``riskmap`` metadata record (the episode, its world, the ego).

    Raises:
        ImportError: the ``recording`` extra (foxglove-sdk) is not installed.
        RuntimeError: the live server could not start (e.g. the port is taken).
    """

    def __init__(self, cfg: EpisodeConfig, metadata: dict[str, Any]) -> None:
        from clients.recording import Recorder

        self.cfg = cfg
        self.path = recording_path(cfg)
        self.recorder: Recorder = Recorder(
            self.path,
            live=cfg.live,
            host=cfg.live_host,
            port=cfg.live_port,
            allow_overwrite=True,
            metadata=metadata,
        )
        self.cycle_ms: list[float] = []

    @property
    def cycles(self) -> int:
        """Steps recorded so far."""
        return self.recorder.cycles

    def step(self, t: float, step: int, driver: Driver, ep: Any) -> None:
        """Record step ``step`` at scene time ``t`` (s): what ``driver`` sent and was answered
        this step, or (a driver that asks for no plan) the scene from ``ep.request(step)``."""
        t0 = time.perf_counter()
        extra: dict[str, float] = {"step": float(step)}
        sent = driver.answer is not None or driver.failure is not None
        if sent and driver.request is not None:
            if driver.build_ms is not None:
                extra["request_build_ms"] = float(driver.build_ms)
            self.recorder.cycle(
                t,
                driver.request,
                driver.answer,
                latency_ms=driver.latency_ms,
                error=driver.failure if driver.answer is None else None,
                extra=extra,
            )
        else:
            self.recorder.cycle(t, ep.request(step), None, extra=extra)
        self.cycle_ms.append((time.perf_counter() - t0) * 1e3)

    def close(self) -> None:
        """Finish the file and stop the live server."""
        self.recorder.close()

    def p50_ms(self) -> float | None:
        """The recorder's median time per step, ms (None before the first step)."""
        return percentile(self.cycle_ms, 50)


__all__ = ["EpisodeRecorder", "recording_name", "recording_path"]
