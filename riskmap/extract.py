"""Frames of a :class:`~riskmap.scene.Scene` as plan-v1 requests, and their logged futures.

One code path for every source (AV2, Lyft, SUMO, ...): :func:`extract_request` builds the request
document a vehicle would have sent at frame ``k``; :func:`extract_truth` gives what then happened;
:func:`frames_with_history` lists the frames where both are complete. Everything stays in the
scene's map frame (metres, radians CCW from +x, m/s); ``t`` is seconds relative to frame ``k``.

How ``map.route`` is chosen (the ego's logged future stands in for a navigation route):

1. The needed length is ``max(speed, ROUTE_MIN_SPEED) x route_ahead_s`` plus
   ``route_margin_m``, from the current speed only. (It was the arc length of the ego's logged
   path over the next ``route_ahead_s``: the route lines' lengths then told a learner how far
   the ego would drive, correlation 0.9999 with the logged 3 s travel.)
2. Candidate current lanes are vehicle/bus lanes (bike lanes never) whose centerline near the
   ego is aligned with its heading (within 60 deg); those within ``TIE_M`` of the nearest are kept,
   since lanes overlap where they split.
3. From each candidate, every successor sequence reaching the needed length is enumerated; each
   is concatenated into one polyline, cut to ``ROUTE_BEHIND_M`` behind the ego ... needed length
   ahead, and scored by the mean distance of the ego's position and logged future positions (up
   to the needed length) to it, plus a small penalty on total turning (a tie-breaker where the
   future does not reach a fork). The best one is ``route[0]``.
4. The left and right neighbours of the current lane (vehicle/bus lanes heading the ego's way)
   give ``route[1:]``, following successors the same way.

If no lane is aligned, the nearest lanes are candidates regardless of heading. A map with no
vehicle/bus lane at all (e.g. the Lyft sample, shipped without its semantic map) yields one line,
``"ego-heading"``, straight along the ego's heading (never the logged future, which would leak).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from riskmap.contract import AGENT_TYPES, LIGHT_STATES, MAX_HISTORY_ROWS
from riskmap.geometry.polyline import (
    join_polylines,
    nearest_on_polylines,
    project_points,
    segment_distance,
    slice_polyline,
)
from riskmap.scene import Lane, Scene, SceneError
from riskmap.types import NDArrayBool, NDArrayF64, NDArrayInt

ROUTE_BEHIND_M = 10.0  # m of reference line kept behind the ego
ROUTE_MIN_SPEED = 10.0  # m/s: the route reaches at least this speed x route_ahead_s ahead
TIE_M = 1.5  # m: aligned lanes this close to the nearest one are all current-lane candidates
ALIGN_COS = float(np.cos(np.deg2rad(60.0)))
TURN_PENALTY = 0.01  # m of mean distance per radian of total turning (tie-breaker)
MAX_PATHS = 64  # successor sequences enumerated per start lane
MAX_AGENTS = 128
DRIVABLE = ("vehicle", "bus")


# ---------------------------------------------------------------------------------------------
# Polyline helpers (all (P, 2) map frame, metres)
# ---------------------------------------------------------------------------------------------
def _turning(line: NDArrayF64) -> float:
    """Total absolute heading change along a polyline (P, 2), rad."""
    h = np.arctan2(*np.diff(line, axis=0)[:, ::-1].T)
    return float(np.abs(np.angle(np.exp(1j * np.diff(h)))).sum()) if h.size > 1 else 0.0


def _min_distance(xy: NDArrayF64, poly: NDArrayF64, closed: bool) -> float:
    """Distance (m) from point xy (2,) to the polyline or (closed) polygon outline poly (P, 2)."""
    b = np.roll(poly, -1, axis=0) if closed else poly[1:]
    a = poly if closed else poly[:-1]
    return float(segment_distance(xy[None], a, b)[0].min())


# ---------------------------------------------------------------------------------------------
# Route
# ---------------------------------------------------------------------------------------------
@dataclass
class _RouteLine:
    lane_ids: list[str]
    centerline: NDArrayF64  # (P, 2)
    score: float


def _length(line: NDArrayF64) -> float:
    """Arc length (m) of a polyline (P, 2)."""
    return float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())


def _best_path(
    start: Lane, lanes: dict[str, Lane], ego_xy: NDArrayF64, fit_xy: NDArrayF64, need: float
) -> _RouteLine:
    """Best successor sequence from ``start`` (the ego projected on it) reaching ``need`` m ahead.

    ``ego_xy`` (2,) m; ``fit_xy`` (M, 2) m: the ego's position and logged future positions the
    line should pass near. The line runs ``ROUTE_BEHIND_M`` behind the ego to ``need`` ahead.
    """
    s0 = float(project_points(ego_xy[None], start.centerline)[1][0])
    paths: list[list[str]] = []
    stack = [([start.id], _length(start.centerline) - s0)]
    while stack and len(paths) < MAX_PATHS:
        ids, reach = stack.pop()
        nxt = [s for s in lanes[ids[-1]].successors if s in lanes and s not in ids]
        if reach >= need or not nxt:
            paths.append(ids)
            continue
        stack.extend(([*ids, s], reach + _length(lanes[s].centerline)) for s in reversed(nxt))
    best: _RouteLine | None = None
    for ids in paths:
        line = slice_polyline(
            join_polylines([lanes[i].centerline for i in ids]), s0 - ROUTE_BEHIND_M, s0 + need
        )
        score = float(project_points(fit_xy, line)[0].mean()) + TURN_PENALTY * _turning(line)
        if best is None or score < best.score:
            best = _RouteLine(ids, line, score)
    assert best is not None
    return best


def _route(scene: Scene, k: int, route_ahead_s: float, route_margin_m: float) -> list[_RouteLine]:
    """Reference lines for frame k, current lane first (see the module docstring)."""
    tr = scene.tracks
    e = tr.ego_index
    ego_xy, ego_yaw = tr.states[e, k, :2], float(tr.states[e, k, 2])
    fut = np.flatnonzero(tr.valid[e, k + 1 :]) + k + 1
    path_xy = np.concatenate([ego_xy[None], tr.states[e, fut, :2]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path_xy, axis=0), axis=1))])
    # the length from the current speed, never from the logged future (which it would leak)
    ahead = max(float(np.hypot(*tr.states[e, k, 3:5])), ROUTE_MIN_SPEED) * route_ahead_s
    need = ahead + route_margin_m
    fit_xy = path_xy[arc <= need]

    drivable = {ln.id: ln for ln in scene.map.lanes if ln.lane_type in DRIVABLE}
    if not drivable:
        heading = np.array([np.cos(ego_yaw), np.sin(ego_yaw)])
        line = ego_xy + np.array([[-ROUTE_BEHIND_M], [need]]) * heading
        return [_RouteLine(["ego-heading"], line, 0.0)]
    cand = list(drivable.values())
    dist, heading = nearest_on_polylines(ego_xy, [ln.centerline for ln in cand])
    ok = np.cos(heading - ego_yaw) > ALIGN_COS
    if not ok.any():
        ok[:] = True
    near = ok & (dist <= dist[ok].min() + TIE_M)
    main = min(
        (_best_path(cand[i], drivable, ego_xy, fit_xy, need) for i in np.flatnonzero(near)),
        key=lambda r: r.score,
    )
    lines = [main]
    current = drivable[main.lane_ids[0]]
    for side in (current.left_id, current.right_id):
        if side is None or side not in drivable:
            continue
        _, _, hs = project_points(ego_xy[None], drivable[side].centerline)
        if np.cos(hs[0] - ego_yaw) > ALIGN_COS:
            lines.append(_best_path(drivable[side], drivable, ego_xy, fit_xy, need))
    return lines


def _line_id(ids: list[str]) -> str:
    joined = ">".join(ids)
    return joined if len(joined) <= 128 else f"{ids[0][:100]}>+{len(ids) - 1}"


# ---------------------------------------------------------------------------------------------
# Request
# ---------------------------------------------------------------------------------------------
def _rows(scene: Scene, n: int, frames: NDArrayInt, k: int) -> list[list[float]]:
    """Plan-v1 rows [t, x, y, yaw, vx, vy] of track n at its valid frames among ``frames``."""
    f = frames[scene.tracks.valid[n, frames]]
    t = np.round(scene.timestamps[f] - scene.timestamps[k], 6)
    return cast(list[list[float]], np.column_stack([t, scene.tracks.states[n, f]]).tolist())


def extract_request(
    scene: Scene,
    k: int,
    *,
    radius: float = 80.0,
    history: int = 16,
    route_ahead_s: float = 3.0,
    route_margin_m: float = 30.0,
    num_samples: int = 400,
) -> dict[str, Any]:
    """The plan-v1 request document (JSON-ready dict, map frame) the ego would send at frame k.

    Args:
        scene: any source's scene.
        k: frame index; the ego must be valid there.
        radius: m around the ego for agents, lanes, crosswalks, lights and static obstacles.
        history: frames of history, ending at k (at most 16); only valid frames become rows,
            ``t`` relative to frame k, the ego's last row at ``t == 0``.
        route_ahead_s, route_margin_m: the route reaches ``max(speed, ROUTE_MIN_SPEED) x
            route_ahead_s`` plus ``route_margin_m`` ahead (see the module docstring).
        num_samples: ``options.num_samples``.

    Returns:
        ``{"request_id", "ego", "agents", "map", "options"}``. Agents are the other tracks valid at
        k within ``radius`` (nearest first, at most 128) with their valid rows in the window;
        ``map.lanes`` are the lanes within ``radius`` not used by any route line.

    Raises:
        SceneError: k out of range, the ego not valid at k, or history outside 1..16.
    """
    tr = scene.tracks
    if not 0 <= k < scene.num_frames:
        raise SceneError(f"frame {k} outside 0..{scene.num_frames - 1}")
    if not tr.valid[tr.ego_index, k]:
        raise SceneError(f"scene {scene.scene_id!r}: the ego is not valid at frame {k}")
    if not 1 <= history <= MAX_HISTORY_ROWS:
        raise SceneError(f"history must be 1..{MAX_HISTORY_ROWS}, got {history}")
    e = tr.ego_index
    frames = np.arange(max(0, k - history + 1), k + 1)
    ego_xy = tr.states[e, k, :2]

    dist = np.linalg.norm(tr.states[:, k, :2] - ego_xy, axis=1)
    near = tr.valid[:, k] & (dist <= radius)
    near[e] = False
    order = np.flatnonzero(near)[np.argsort(dist[near], kind="stable")][:MAX_AGENTS]
    agents = [
        {
            "id": tr.track_ids[n],
            "type": AGENT_TYPES[tr.types[n]].value,
            "length": float(tr.sizes[n, 0]),
            "width": float(tr.sizes[n, 1]),
            "states": _rows(scene, n, frames, k),
        }
        for n in order
    ]

    route = _route(scene, k, route_ahead_s, route_margin_m)
    lanes = scene.map.lane_by_id()
    on_route = {i for r in route for i in r.lane_ids}
    route_doc = []
    for r in route:
        item: dict[str, Any] = {"id": _line_id(r.lane_ids), "centerline": r.centerline.tolist()}
        # SUMO names junction-internal lanes ":..."; their limit is a curve speed, not the road's
        ordered = sorted(r.lane_ids, key=lambda i: i.startswith(":"))
        limits = [lanes[i].speed_limit for i in ordered if i in lanes]
        limit = next((v for v in limits if v is not None and 0.0 < v <= 70.0), None)
        if limit is not None:
            item["speed_limit"] = float(limit)
        route_doc.append(item)

    m = scene.map
    lane_dist: NDArrayF64 | list[float] = (
        nearest_on_polylines(ego_xy, [ln.centerline for ln in m.lanes])[0] if m.lanes else []
    )
    return {
        "request_id": f"{scene.scene_id}/{k}",
        "ego": {
            "length": float(tr.sizes[e, 0]),
            "width": float(tr.sizes[e, 1]),
            "states": _rows(scene, e, frames, k),
        },
        "agents": agents,
        "map": {
            "route": route_doc,
            "lanes": [
                {"id": ln.id, "centerline": ln.centerline.tolist()}
                for ln, dist_m in zip(m.lanes, lane_dist, strict=True)
                if ln.id not in on_route and dist_m <= radius
            ],
            "crosswalks": [
                {"id": c.id, "polygon": c.polygon.tolist()}
                for c in m.crosswalks
                if _min_distance(ego_xy, c.polygon, True) <= radius
            ],
            "traffic_lights": [
                {
                    "id": tl.id,
                    "stop_line": tl.stop_line.tolist(),
                    "state": LIGHT_STATES[tl.states[k]].value,
                }
                for tl in m.traffic_lights
                if _min_distance(ego_xy, tl.stop_line, False) <= radius
            ],
            "static_obstacles": [
                {"id": s.id, "polygon": s.polygon.tolist()}
                for s in m.static_obstacles
                if (s.valid is None or s.valid[k])
                and _min_distance(ego_xy, s.polygon, True) <= radius
            ],
        },
        "options": {"num_samples": int(num_samples)},
    }


# ---------------------------------------------------------------------------------------------
# Truth and frame selection
# ---------------------------------------------------------------------------------------------
@dataclass
class FrameTruth:
    """What happened after frame k (map frame). Invalid entries are zero-filled.

    Attributes:
        t: (H,) seconds after frame k (0.1 ... H * dt for a regular log).
        ego: (H, 5) ego ``[x, y, yaw, vx, vy]``; ``ego_valid`` (H,) bool.
        agent_ids: the M non-ego tracks valid at some future frame.
        agent_boxes: (M, H, 5) ``[x, y, yaw, length, width]``; ``agent_valid`` (M, H) bool.
    """

    scene_id: str
    k: int
    t: NDArrayF64
    ego: NDArrayF64
    ego_valid: NDArrayBool
    agent_ids: list[str]
    agent_boxes: NDArrayF64
    agent_valid: NDArrayBool


def extract_truth(scene: Scene, k: int, horizon: int = 30) -> FrameTruth:
    """The logged future of frames k+1 ... k+horizon (frames past the log's end are invalid)."""
    tr = scene.tracks
    K = scene.num_frames
    if not 0 <= k < K:
        raise SceneError(f"frame {k} outside 0..{K - 1}")
    steps = np.arange(k + 1, k + 1 + horizon)
    inside = steps < K
    f = np.minimum(steps, K - 1)
    valid = tr.valid[:, f] & inside
    t: NDArrayF64 = np.where(
        inside, scene.timestamps[f] - scene.timestamps[k], (steps - k) * scene.dt
    )
    states = np.where(valid[..., None], tr.states[:, f], 0.0)
    e = tr.ego_index
    others = np.flatnonzero(valid.any(axis=1) & (np.arange(tr.num_tracks) != e))
    boxes = np.concatenate(
        [
            states[others, :, :3],
            np.broadcast_to(tr.sizes[others, None, :], (others.size, horizon, 2)),
        ],
        axis=-1,
    )
    boxes = np.where(valid[others, :, None], boxes, 0.0)
    return FrameTruth(
        scene_id=scene.scene_id,
        k=k,
        t=np.round(t, 6),
        ego=states[e],
        ego_valid=valid[e],
        agent_ids=[tr.track_ids[n] for n in others],
        agent_boxes=boxes,
        agent_valid=valid[others],
    )


def window_frames(valid: NDArrayBool, history: int, horizon: int, stride: int = 1) -> list[int]:
    """Frames k (k % stride == 0) with ``valid`` (K,) True on all of k-history+1 ... k+horizon."""
    ok = np.asarray(valid, dtype=np.int64)
    before, after = history - 1, horizon
    K = ok.size
    if before + after + 1 > K:
        return []
    c = np.concatenate([[0], np.cumsum(ok)])
    ks = np.arange(before, K - after)
    ks = ks[c[ks + after + 1] - c[ks - before] == before + after + 1]
    return cast(list[int], ks[ks % stride == 0].tolist())


def frames_with_history(scene: Scene, history: int = 16, horizon: int | None = 30) -> list[int]:
    """Frames k with the ego valid on all of k-history+1 ... k (and k+1 ... k+horizon if given)."""
    return window_frames(scene.tracks.valid[scene.tracks.ego_index], history, horizon or 0)
