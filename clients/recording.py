"""Recordings of planning cycles for Foxglove: an MCAP file, a live WebSocket view, or both.

A :class:`Recorder` turns each planning cycle (the plan-v1 request as sent, the decoded answer,
the stage timings) into one message on each of the channels of :data:`CHANNELS`, logged at the
cycle's *scene* time, so that Foxglove's timeline scrubs the episode. It writes through the
Foxglove SDK (``foxglove-sdk``, the ``recording`` extra): the channels live in a
``foxglove.Context`` of their own, and each sink subscribes to that context: an MCAP file
(``foxglove.open_mcap``) and/or the Foxglove WebSocket server (``foxglove.start_server``, the
live view). One call to :meth:`Recorder.cycle` reaches every sink.

Use from any planning loop (replay, closed loop)::

    from clients.recording import RECORD_OPTIONS, Recorder

    with Recorder("episode.mcap", live=False) as rec:
        for t, request in cycles:                        # t: scene time, s, increasing
            request = {**request, "options": {**request.get("options", {}), **RECORD_OPTIONS}}
            result = client.plan(request)
            rec.cycle(t, request, result.document, latency_ms=result.latency_ms)
        # a failed cycle: rec.cycle(t, request, None, error={"status": 503, "detail": "..."})

The drawn scene comes from the request (boxes, map, lights), so a failed cycle still shows it;
the plan channels then carry empty messages (no entities, a grid without cells), which also
clears the previous plan from the view. Channels, frames and what each shows:
``docs/clients.md``; the messages themselves: :mod:`clients.recording_scene`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import foxglove
import orjson
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from foxglove.messages import FrameTransform, Grid, SceneUpdate

from clients import recording_scene as scene
from clients.results import PlanAnswer
from riskmap.contract import TIMING_KEYS, ErrorResponse, PlanRequest, PlanResponse

# what a recorded cycle must ask the service for: every sample's points and per-point risk
# (the samples and the risk map) and the agents' predicted modes (docs/api.md)
RECORD_OPTIONS: dict[str, Any] = {"return": "full", "predictions": True, "output_frame": "map"}
STAGES: tuple[str, ...] = TIMING_KEYS
DEFAULT_LIVE_PORT = 8765
COMPRESSION = {"lz4": MCAPCompression.Lz4, "zstd": MCAPCompression.Zstd}

TIMINGS_SCHEMA: dict[str, Any] = {
    "title": "riskmap.CycleTimings",
    "description": "One planning cycle's stage times (ms) and plan size, for plotting.",
    "type": "object",
    "properties": {
        **{k: {"type": ["number", "null"], "description": f"server {k} ms"} for k in STAGES},
        "latency": {"type": ["number", "null"], "description": "client round trip, ms"},
        "samples": {"type": ["integer", "null"]},
        "valid_samples": {"type": ["integer", "null"]},
        "requested_samples": {"type": ["integer", "null"]},
        "agents": {"type": "integer"},
        "status": {
            "type": "string",
            "description": "ok, degraded, fallback, error, or none (no plan was asked for)",
        },
        "error": {"type": ["string", "null"]},
        "extra": {"type": "object", "description": "the caller's own figures (ms or counts)"},
    },
}
RESPONSE_OMITTED = "samples.points, samples.point_risk, predictions (drawn on their own channels)"


def _protobuf(schema: foxglove.Schema) -> tuple[str, foxglove.Schema]:
    return "protobuf", schema


def _json(title: str, schema: dict[str, Any]) -> tuple[str, foxglove.Schema]:
    data = orjson.dumps({**schema, "title": title})
    return "json", foxglove.Schema(name=title, encoding="jsonschema", data=data)


# topic -> (message encoding, schema); the order is the order of the messages within a cycle
CHANNELS: dict[str, tuple[str, foxglove.Schema]] = {
    "/tf": _protobuf(FrameTransform.get_schema()),
    "/scene/map": _protobuf(SceneUpdate.get_schema()),
    "/scene/traffic_lights": _protobuf(SceneUpdate.get_schema()),
    "/scene/boxes": _protobuf(SceneUpdate.get_schema()),
    "/scene/predictions": _protobuf(SceneUpdate.get_schema()),
    "/plan/samples": _protobuf(SceneUpdate.get_schema()),
    "/plan/trajectory": _protobuf(SceneUpdate.get_schema()),
    "/plan/risk_map": _protobuf(Grid.get_schema()),
    "/plan/request": _json("riskmap.PlanRequest", PlanRequest.model_json_schema(by_alias=True)),
    "/plan/response": _json(
        "riskmap.PlanAnswer",
        {"anyOf": [PlanResponse.model_json_schema(), ErrorResponse.model_json_schema()]},
    ),
    "/plan/timings": _json("riskmap.CycleTimings", TIMINGS_SCHEMA),
}
CHANNEL_METADATA: dict[str, dict[str, str]] = {
    "/plan/response": {"omitted": RESPONSE_OMITTED},
}


def _dumps(doc: Any) -> bytes:
    return orjson.dumps(doc, option=orjson.OPT_SERIALIZE_NUMPY)


def recorded_response(response: Mapping[str, Any]) -> dict[str, Any]:
    """The answer as ``/plan/response`` records it: without the bulky arrays that other
    channels draw (:data:`RESPONSE_OMITTED`)."""
    doc = {k: v for k, v in response.items() if k != "predictions"}
    samples = doc.get("samples")
    if isinstance(samples, Mapping):
        doc["samples"] = {k: v for k, v in samples.items() if k not in ("points", "point_risk")}
    return doc


def timings_message(
    request: Mapping[str, Any],
    response: Mapping[str, Any] | None,
    *,
    latency_ms: float | None = None,
    error: Mapping[str, Any] | None = None,
    extra: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """``/plan/timings``: flat numbers (server stages in ms, the client's round trip, sample
    counts) so that a Plot panel takes ``/plan/timings.planning`` and the like. ``status`` is
    the answer's, ``error`` for a failed cycle, ``none`` where no plan was asked for (neither
    an answer nor an error: the scene only, e.g. SUMO's own driver in the closed loop)."""
    timing = (response or {}).get("timing_ms") or {}
    samples = (response or {}).get("samples") or {}
    valid = samples.get("valid")
    return {
        **{k: timing.get(k) for k in STAGES},
        "latency": latency_ms,
        "samples": samples.get("count"),
        "valid_samples": None if valid is None else int(sum(bool(v) for v in valid)),
        "requested_samples": (request.get("options") or {}).get("num_samples"),
        "agents": len(request.get("agents") or []),
        "status": response.get("status", "error")
        if response is not None
        else ("error" if error is not None else "none"),
        "error": None if error is None else f"{error.get('status')}: {error.get('detail')}",
        "extra": dict(extra or {}),
    }


class Recorder:
    """Logs planning cycles to an MCAP file and/or a live Foxglove WebSocket server.

    Args:
        path: the ``.mcap`` file to write (its folder is created); None: no file.
        live: also serve the channels over the Foxglove WebSocket protocol.
        host, port: where the live server listens (port 0: a free one, see :attr:`live_port`).
        allow_overwrite: replace an existing file.
        metadata: written to the file as the metadata record ``riskmap`` (scene, service, ...).
        compression: the file's chunk compression, ``lz4`` (default: on the AV2 replay it cost
            ~11 ms less per cycle than zstd, for files 1.3-1.6x larger) or ``zstd``.

    Raises:
        ValueError: neither a file nor the live view was asked for.
        FileExistsError: ``path`` exists and ``allow_overwrite`` is False.
    """

    def __init__(
        self,
        path: str | Path | None = None,
        *,
        live: bool = False,
        host: str = "127.0.0.1",
        port: int = DEFAULT_LIVE_PORT,
        allow_overwrite: bool = False,
        metadata: Mapping[str, Any] | None = None,
        compression: str = "lz4",
    ) -> None:
        if compression not in COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(COMPRESSION)}")
        if path is None and not live:
            raise ValueError("a recorder needs a file, the live view or both")
        self.path = None if path is None else Path(path)
        self.context = foxglove.Context()
        self.cycles = 0
        self.bytes_logged = 0  # payload bytes handed to the sinks (before MCAP's compression)
        self._last_ns: int | None = None
        self._mcap: foxglove.mcap.MCAPWriter | None = None
        self._server: foxglove.WebSocketServer | None = None
        if self.path is not None:
            if self.path.exists() and not allow_overwrite:
                raise FileExistsError(f"{self.path} exists (allow_overwrite to replace it)")
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._mcap = foxglove.open_mcap(
                self.path,
                allow_overwrite=True,
                context=self.context,
                writer_options=MCAPWriteOptions(compression=COMPRESSION[compression]),
            )
            if metadata:
                self._mcap.write_metadata("riskmap", {k: str(v) for k, v in metadata.items()})
        self._live_port: int | None = None
        if live:
            self._server = foxglove.start_server(
                name="riskmap", host=host, port=port, context=self.context
            )
            self._live_port = self._server.port
        self._channels = {
            topic: foxglove.Channel(
                topic,
                schema=schema,
                message_encoding=encoding,
                context=self.context,
                metadata=CHANNEL_METADATA.get(topic),
            )
            for topic, (encoding, schema) in CHANNELS.items()
        }

    @property
    def live_port(self) -> int | None:
        """The live server's port (None without the live view)."""
        return self._live_port

    def _log(self, topic: str, payload: bytes, ns: int) -> None:
        self._channels[topic].log(payload, log_time=ns)
        self.bytes_logged += len(payload)

    def cycle(
        self,
        scene_time: float,
        request: Mapping[str, Any],
        response: Mapping[str, Any] | PlanAnswer | None,
        *,
        latency_ms: float | None = None,
        error: Mapping[str, Any] | None = None,
        extra: Mapping[str, float] | None = None,
    ) -> None:
        """Log one planning cycle: one message on every channel of :data:`CHANNELS`.

        Args:
            scene_time: the cycle's scene time, s (>= 0, increasing from cycle to cycle): the
                log time of all its messages and the timestamp in their headers.
            request: the plan-v1 document as sent (map frame). For the samples, the risk map
                and the predictions it must have asked for :data:`RECORD_OPTIONS`.
            response: the decoded answer (a ``PlanAnswer``, whose parsed arrays are used, or
                its ``document``), or None where the cycle failed; then ``error`` (e.g.
                ``{"status": 503, "detail": "..."}``) is recorded on ``/plan/response`` and
                ``/plan/timings``. Neither (None and no ``error``): a cycle that asked for no
                plan, the scene only (``/plan/response`` ``{}``, ``/plan/timings.status``
                ``none``).
            latency_ms: the client's round trip, ms.
            extra: the caller's own figures for ``/plan/timings.extra`` (e.g. a simulator step).

        Raises:
            ValueError: ``scene_time`` is not after the previous cycle's, or not finite.
        """
        ns = scene.log_time_ns(scene_time)
        if self._last_ns is not None and ns <= self._last_ns:
            raise ValueError(
                f"scene time {scene_time} s is not after the previous cycle's "
                f"{self._last_ns / 1e9} s (one recording per episode)"
            )
        t = scene_time
        parsed = response.samples if isinstance(response, PlanAnswer) else None
        if isinstance(response, PlanAnswer):
            response = response.document
        builders: list[tuple[str, Callable[[], bytes]]] = [
            ("/tf", lambda: scene.frame_transform(t, request)),
            ("/scene/map", lambda: scene.map_scene(t, request)),
            ("/scene/traffic_lights", lambda: scene.lights_scene(t, request)),
            ("/scene/boxes", lambda: scene.boxes(t, request)),
        ]
        answer = scene.with_arrays(response or {}, parsed)
        ok = response is not None and "trajectory" in response
        empty_scene = scene.empty_scene(t)
        builders += [
            ("/scene/predictions", lambda: scene.predictions_scene(t, request, answer)),
            ("/plan/samples", lambda: scene.samples_scene(t, request, answer)),
            (
                "/plan/trajectory",
                (lambda: scene.trajectory_scene(t, request, answer)) if ok else lambda: empty_scene,
            ),
            ("/plan/risk_map", lambda: scene.risk_grid(t, request, answer)),
        ]
        answer_doc = recorded_response(response) if response is not None else dict(error or {})
        timings = timings_message(
            request, response, latency_ms=latency_ms, error=error, extra=extra
        )
        payloads = [(topic, build()) for topic, build in builders]
        payloads += [
            ("/plan/request", _dumps(request)),
            ("/plan/response", _dumps(answer_doc)),
            ("/plan/timings", _dumps(timings)),
        ]
        for topic, payload in payloads:
            self._log(topic, payload, ns)
        self._last_ns = ns
        self.cycles += 1

    def close(self) -> None:
        """Finish the file (its summary and index) and stop the live server."""
        if self._mcap is not None:
            self._mcap.close()
            self._mcap = None
        if self._server is not None:
            self._server.stop()
            self._server = None
        for ch in self._channels.values():
            ch.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def with_record_options(request: Mapping[str, Any]) -> dict[str, Any]:
    """``request`` (not modified) with :data:`RECORD_OPTIONS` merged into its options."""
    options = dict(request.get("options") or {})
    return {**request, "options": {**options, **RECORD_OPTIONS}}


__all__ = [
    "CHANNELS",
    "DEFAULT_LIVE_PORT",
    "RECORD_OPTIONS",
    "Recorder",
    "recorded_response",
    "timings_message",
    "with_record_options",
]
