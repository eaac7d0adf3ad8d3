"""Open-loop replay of a logged scene through the service (``riskmap-client replay``).

A :class:`~riskmap.scene.Scene` read by the ``riskmap.io`` readers (AV2 motion forecasting, AV2
sensor, Lyft; these need the ``data`` extra) is streamed frame by frame: for every frame ``k``
where the ego has ``history`` frames of history (:func:`riskmap.extract.frames_with_history`),
the request :func:`riskmap.extract.extract_request` builds is sent at ``rate`` Hz (0: as fast as
the answers come), one in flight at a time. Open loop: the ego follows its log whatever is
planned, so each plan is compared with the logged future.

Per frame, over the part of the 3 s horizon the log covers (``horizon_s``, up to 3.0 s; frames
near the end of the log have less), with :mod:`riskmap.metrics`:

- ``ade``, ``fde``: mean and final displacement of the plan from the logged ego positions (m);
  ``fde_lat``, ``fde_lon``: the final error across and along the logged heading (m). The plan
  is interpolated at the log's timestamps.
- ``collision_1s`` / ``2s`` / ``3s``: the planned ego box overlaps a logged agent box by then
  (agents only where they are logged).
- ``off_route``: a planned point farther than 2 m from every route line of the request.
- ``jerk``: the plan's mean absolute longitudinal jerk (m/s^3).

Reported: latency (client-side, ms) p50/p95/p99/max, the server's ``total``, plan statuses,
errors by status, frames sent late (rate mode: the previous answer came after the frame's
tick; the frame is then sent at once and the ticks restart from it, so every frame is sent and
none is sent early), and the metrics' means over the frames (all frames with some logged future, and
separately the frames with the whole 3 s).

With a :class:`clients.recording.Recorder` (``riskmap-client replay --record FILE.mcap`` and/or
``--live``), every frame asks for ``return: full`` and the agents' predictions
(:data:`clients.recording.RECORD_OPTIONS`) and is recorded at its scene time, failed frames
included (their request and error); the metrics are the same.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from clients.client import PlanClient
from clients.load import latency_stats
from clients.results import (
    PlanAnswer,
    PlanClientError,
    PlanError,
    PlanResponseError,
    PlanTimeoutError,
)
from riskmap.extract import extract_request, extract_truth, frames_with_history
from riskmap.metrics import (
    ade,
    collision_rates,
    fde,
    fde_lat_lon,
    mean_abs_jerk,
    off_route,
)
from riskmap.scene import Scene, SceneError

if TYPE_CHECKING:
    from clients.recording import Recorder

REPLAY_SOURCES: tuple[str, ...] = ("av2-motion", "av2-sensor", "lyft")
HORIZON = 30  # steps of the plan (0.1 ... 3.0 s)
FULL_HORIZON_S = 2.95  # s: a frame whose log covers this much counts as a full-horizon frame
T_TOLERANCE_S = 0.05  # s: logged steps this far past the plan's last step still count
METRIC_KEYS: tuple[str, ...] = (
    "ade",
    "fde",
    "fde_lat",
    "fde_lon",
    "horizon_s",
    "collision_1s",
    "collision_2s",
    "collision_3s",
    "off_route",
    "jerk",
)

__all__ = ["REPLAY_SOURCES", "frame_metrics", "read_scene", "replay"]


def read_scene(source: str, path: str | Path, scene_index: int = 0) -> Scene:
    """Read one log with the ``riskmap.io`` reader of ``source`` (``av2-motion``: a scenario
    folder; ``av2-sensor``: a log folder; ``lyft``: a ``.zarr`` store, scene ``scene_index``).

    Raises:
        SceneError: a missing or malformed input (the reader's message).
        ImportError: the ``data`` extra (pyarrow, zarr) is not installed.
    """
    path = Path(path)
    if not path.exists():
        raise SceneError(f"{path}: no such file or folder")
    if source == "av2-motion":
        from riskmap.io.av2 import read_av2_scenario

        return read_av2_scenario(path)
    if source == "av2-sensor":
        from riskmap.io.av2_sensor import read_av2_sensor_log

        return read_av2_sensor_log(path)
    if source == "lyft":
        from riskmap.io.lyft import read_lyft_zarr

        return read_lyft_zarr(path, scene_index=scene_index)
    raise ValueError(f"unknown source {source!r}; one of {REPLAY_SOURCES}")


def _pad_lines(lines: list[Any]) -> tuple[np.ndarray, np.ndarray]:
    """Polylines (P_i, 2) as (1, R, P, 2) padded coordinates and a (1, R, P) mask."""
    arrs = [np.asarray(line, dtype=np.float64).reshape(-1, 2) for line in lines]
    P = max((len(a) for a in arrs), default=2)
    poly = np.zeros((1, max(len(arrs), 1), P, 2))
    mask = np.zeros((1, max(len(arrs), 1), P), dtype=bool)
    for r, a in enumerate(arrs):
        poly[0, r, : len(a)] = a
        mask[0, r, : len(a)] = True
    return poly, mask


def frame_metrics(
    scene: Scene, k: int, request: dict[str, Any], result: PlanAnswer
) -> dict[str, float] | None:
    """Open-loop metrics of one plan (map frame) against the log after frame ``k``; None where
    the log has no future step within the plan's horizon. Keys: :data:`METRIC_KEYS` (m, s,
    0/1 flags, m/s^3)."""
    if result.frame != "map":
        raise ValueError("replay metrics need plans in the map frame")
    truth = extract_truth(scene, k, horizon=HORIZON)
    traj = result.trajectory  # (30, 6) [t, x, y, yaw, v, a]
    t_plan = traj[:, 0]
    mask = truth.ego_valid & (truth.t > 0) & (truth.t <= t_plan[-1] + T_TOLERANCE_S)
    if not mask.any():
        return None
    # the plan at the log's timestamps (H,)
    px = np.interp(truth.t, t_plan, traj[:, 1])
    py = np.interp(truth.t, t_plan, traj[:, 2])
    pyaw = np.interp(truth.t, t_plan, np.unwrap(traj[:, 3]))
    pred_xy = np.stack([px, py], axis=-1)  # (H, 2)
    true_xy = truth.ego[:, :2]  # (H, 2)
    last = int(np.flatnonzero(mask)[-1])
    lat, lon = fde_lat_lon(pred_xy[: last + 1], true_xy[: last + 1], truth.ego[last, 2])

    ego = request["ego"]
    boxes = truth.agent_boxes  # (M, H, 5) [x, y, yaw, length, width]
    sizes = boxes[:, :, 3:5].max(axis=1) if boxes.shape[0] else np.zeros((0, 2))
    agent_mask = truth.agent_valid & mask[None, :]
    coll = collision_rates(
        pred_xy[None],
        pyaw[None],
        np.array([[ego["length"], ego["width"]]]),
        boxes[None, :, :, :2],
        boxes[None, :, :, 2],
        sizes[None],
        agent_mask[None],
        (1.0, 2.0, 3.0),
        scene.dt,
    )
    poly, pmask = _pad_lines([r["centerline"] for r in request["map"]["route"]])
    return {
        "ade": float(ade(pred_xy, true_xy, mask)),
        "fde": float(fde(pred_xy[: last + 1], true_xy[: last + 1])),
        "fde_lat": float(lat),
        "fde_lon": float(lon),
        "horizon_s": float(truth.t[last]),
        "collision_1s": float(coll[1.0][0]),
        "collision_2s": float(coll[2.0][0]),
        "collision_3s": float(coll[3.0][0]),
        "off_route": float(off_route(result.xy[None], poly, pmask)[0]),
        "jerk": float(mean_abs_jerk(result.accel, dt=0.1)),
    }


def _means(rows: list[dict[str, float]]) -> dict[str, Any]:
    out: dict[str, Any] = {"frames": len(rows)}
    for key in METRIC_KEYS:
        vals = [r[key] for r in rows]
        out[key] = round(float(np.mean(vals)), 4) if vals else None
    return out


def replay(
    scene: Scene,
    client: PlanClient,
    *,
    rate: float = 10.0,
    frames: int | None = None,
    history: int = 16,
    num_samples: int | None = None,
    on_frame: Callable[[dict[str, Any]], None] | None = None,
    recorder: Recorder | None = None,
) -> dict[str, Any]:
    """Stream the frames of ``scene`` to the service and return the JSON-ready report.

    Args:
        scene: the log.
        client: a :class:`PlanClient` (its encoding, timeout and retries apply).
        rate: frames per second (10: the log's pace; 0: as fast as the answers come).
        frames: send at most this many frames (the first ones with history; None: all).
        history: frames of history each request carries (1 to 16); frames with fewer valid ego
            frames before them are skipped.
        num_samples: ``options.num_samples`` (the extractor's 400 where None).
        on_frame: called with each frame's record as it is answered.
        recorder: record every frame (asks for :data:`clients.recording.RECORD_OPTIONS`).

    Returns:
        ``scene_id``, ``source``, ``frames_available``, ``frames`` (sent), ``first_frame``,
        ``last_frame``, ``rate_hz``, ``wall_s``, ``statuses`` (plan statuses), ``errors`` (by
        HTTP status or ``connection``/``timeout``/``invalid_response``), ``late_frames``,
        ``latency_ms`` and ``server_total_ms`` (count, mean, min, p50, p95, p99, max),
        ``metrics`` (means over frames with a logged future) and ``metrics_full_horizon``
        (frames whose log covers the whole 3 s), ``per_frame`` (one record per frame: ``k``,
        ``t_s``, ``latency_ms``, ``status`` (with ``warnings`` where there are any) or ``error``
        and ``detail``, and the metrics); with a recorder also ``recording`` (``cycles``,
        ``bytes`` logged, ``cycle_ms``: the recorder's time per frame, count ... max).
    """
    if rate < 0:
        raise ValueError(f"rate must be >= 0 Hz, got {rate}")
    available = frames_with_history(scene, history=history, horizon=None)
    chosen = available if frames is None else available[: max(frames, 0)]
    options: dict[str, Any] = {"return": "summary", "output_frame": "map"}
    if recorder is not None:
        from clients.recording import RECORD_OPTIONS

        options.update(RECORD_OPTIONS)
    if num_samples:
        options["num_samples"] = num_samples
    period = 1.0 / rate if rate > 0 else 0.0

    records: list[dict[str, Any]] = []
    latencies: list[float] = []
    server_total: list[float] = []
    record_ms: list[float] = []
    statuses: Counter[str] = Counter()
    errors: Counter[str] = Counter()
    late = 0
    t0 = time.perf_counter()
    due = t0  # the tick of the next frame
    for k in chosen:
        if period:
            wait = due - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            elif wait < -1e-3:  # the last answer came after this tick: send now, re-anchor
                late += 1
                due = time.perf_counter()
            due += period
        request = extract_request(scene, k, history=history)
        request["options"] = {**(request.get("options") or {}), **options}
        rec: dict[str, Any] = {
            "k": int(k),
            "t_s": round(float(scene.timestamps[k]), 3),
        }
        t_send = time.perf_counter()
        result: PlanAnswer | None = None
        try:
            result = client.plan(request)
        except PlanError as exc:
            rec["error"] = str(exc.status)
            rec["detail"] = exc.detail
        except PlanClientError as exc:
            rec["error"] = (
                "timeout"
                if isinstance(exc, PlanTimeoutError)
                else "invalid_response"
                if isinstance(exc, PlanResponseError)
                else "connection"
            )
            rec["detail"] = str(exc)
        else:
            rec["latency_ms"] = round((time.perf_counter() - t_send) * 1e3, 3)
            rec["status"] = result.status
            rec["server_total_ms"] = result.timing_ms.get("total")
            rec["attempts"] = result.attempts
            if result.warnings:
                rec["warnings"] = result.warnings
            latencies.append(rec["latency_ms"])
            server_total.append(result.timing_ms.get("total", 0.0))
            statuses[result.status] += 1
            m = frame_metrics(scene, k, request, result)
            if m is not None:
                rec.update({key: round(v, 4) for key, v in m.items()})
        if "error" in rec:
            errors[rec["error"]] += 1
        if recorder is not None:
            t_rec = time.perf_counter()
            failed = {"status": rec.get("error"), "detail": rec.get("detail")}
            recorder.cycle(
                float(scene.timestamps[k]),
                request,
                result,
                latency_ms=rec.get("latency_ms"),
                error=None if result is not None else failed,
            )
            record_ms.append((time.perf_counter() - t_rec) * 1e3)
        records.append(rec)
        if on_frame is not None:
            on_frame(rec)
    wall = time.perf_counter() - t0

    with_metrics = [r for r in records if "ade" in r]
    full = [r for r in with_metrics if r["horizon_s"] >= FULL_HORIZON_S]
    recording = (
        {}
        if recorder is None
        else {
            "recording": {
                "cycles": recorder.cycles,
                "bytes": recorder.bytes_logged,
                "cycle_ms": latency_stats(record_ms),
            }
        }
    )
    return {
        "scene_id": scene.scene_id,
        "source": scene.source,
        "frames_available": len(available),
        "frames": len(records),
        "first_frame": int(chosen[0]) if chosen else None,
        "last_frame": int(chosen[-1]) if chosen else None,
        "rate_hz": rate,
        "history": history,
        "wall_s": round(wall, 3),
        "statuses": dict(sorted(statuses.items())),
        "errors": dict(sorted(errors.items())),
        "late_frames": late,
        "latency_ms": latency_stats(latencies),
        "server_total_ms": latency_stats(server_total),
        "metrics": _means(with_metrics),
        "metrics_full_horizon": _means(full),
        **recording,
        "per_frame": records,
    }


def format_report(rep: dict[str, Any]) -> str:
    """A few lines of text for the terminal."""

    def f(v: Any, nd: int = 2) -> str:
        return "-" if v is None else f"{v:.{nd}f}"

    lat, srv, m, mf = (
        rep["latency_ms"],
        rep["server_total_ms"],
        rep["metrics"],
        rep["metrics_full_horizon"],
    )
    lines = [
        f"replay {rep['source']} {rep['scene_id']}: {rep['frames']} of {rep['frames_available']} "
        f"frames (k {rep['first_frame']}..{rep['last_frame']}) at "
        f"{rep['rate_hz'] or 'max'} Hz in {rep['wall_s']:.1f} s, {rep['late_frames']} late",
        f"  statuses {rep['statuses']}  errors {rep['errors']}",
        f"  latency ms  p50 {f(lat['p50'], 1)}  p95 {f(lat['p95'], 1)}  p99 {f(lat['p99'], 1)}  "
        f"max {f(lat['max'], 1)}  (server total p50 {f(srv['p50'], 1)})",
        f"  open loop over {m['frames']} frames (mean horizon {f(m['horizon_s'])} s): "
        f"ADE {f(m['ade'])} m  FDE {f(m['fde'])} m (lat {f(m['fde_lat'])}, lon {f(m['fde_lon'])})",
        f"  full 3 s horizon, {mf['frames']} frames: ADE {f(mf['ade'])} m  FDE {f(mf['fde'])} m",
        f"  collision with logged agents 1/2/3 s {f(m['collision_1s'], 3)}/"
        f"{f(m['collision_2s'], 3)}/{f(m['collision_3s'], 3)}  off-route {f(m['off_route'], 3)}  "
        f"jerk {f(m['jerk'])} m/s^3",
    ]
    return "\n".join(lines)
