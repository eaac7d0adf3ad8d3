"""The Foxglove messages of one planning cycle, from its plan-v1 request and answer.

Frames: ``map`` is the request's map frame (the root); ``ego`` is the ego's box centre at the
cycle's t = 0 with +x along its heading (the service's ego frame), published on ``/tf`` as the
transform ``map -> ego``. Everything is drawn where its coordinates live: the request's boxes,
map and lights and an answer in the map frame under ``map``, the ego box and the risk grid under
``ego``. Every scene message starts by deleting all entities of its topic, so an agent that left
the scene leaves the picture too. Heights: the map at z = 0, lines of the plan a little above.

Each builder takes the scene time ``t`` (s) and returns the encoded protobuf payload of one
message; the JSON documents are plain dicts.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from foxglove.messages import (
    Color,
    CubePrimitive,
    FrameTransform,
    Grid,
    KeyValuePair,
    PackedElementField,
    PackedElementFieldNumericType,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    TextPrimitive,
    Timestamp,
    Vector2,
    Vector3,
)

from clients.recording_proto import LINE_LOOP, entity_header, line_records, scene_update
from riskmap.geometry.se2 import SE2
from riskmap.types import NDArrayF64

MAP_FRAME, EGO_FRAME = "map", "ego"
BOX_HEIGHT = 1.5  # m, the height of the drawn boxes
TYPE_RGBA: dict[str, tuple[float, float, float, float]] = {
    "vehicle": (1.0, 0.55, 0.1, 0.85),
    "pedestrian": (0.2, 0.8, 0.3, 0.85),
    "cyclist": (0.9, 0.2, 0.2, 0.85),
    "unknown": (0.65, 0.65, 0.2, 0.85),
}
EGO_RGBA = (0.6, 0.25, 0.85, 0.9)
LIGHT_RGBA: dict[str, tuple[float, float, float, float]] = {
    "red": (0.95, 0.1, 0.1, 1.0),
    "yellow": (1.0, 0.85, 0.0, 1.0),
    "green": (0.1, 0.85, 0.2, 1.0),
    "unknown": (0.6, 0.6, 0.6, 1.0),
}
ROUTE_RGBA = (0.25, 0.45, 1.0, 0.8)
LANE_RGBA = (0.7, 0.7, 0.7, 0.6)
CROSSWALK_RGBA = (0.9, 0.9, 0.9, 0.7)
OBSTACLE_RGBA = (0.9, 0.15, 0.15, 0.9)
INVALID_RGBA = (0.5, 0.5, 0.5, 0.25)
CHOSEN_RGBA = (1.0, 0.1, 0.8, 1.0)
FALLBACK_RGBA = (1.0, 0.0, 0.0, 1.0)
# cost ramp of the valid samples, cheapest first: green, yellow, red
COST_RAMP = np.array([[0.1, 0.8, 0.2], [1.0, 0.85, 0.1], [0.9, 0.1, 0.1]])
ELLIPSE_TIMES_S = (1.0, 2.0, 3.0)  # s: where each mode's 1-sigma ellipse is drawn
ELLIPSE_POINTS = 24
MIN_MODE_PROB = 0.05  # modes less likely than this get no ellipses (their mean is drawn)
FAR_M = 2000.0  # m: a predicted agent farther than this from the ego is a placeholder, not drawn
RISK_CELL_M = 0.5  # m: risk grid cell (grown so that the grid has at most RISK_MAX_CELLS a side)
RISK_MAX_CELLS = 256
Z_MAP, Z_PRED, Z_SAMPLES, Z_CHOSEN = 0.0, 0.05, 0.1, 0.2


def timestamp(t: float) -> Timestamp:
    """Scene time ``t`` (s, >= 0) as a protobuf timestamp."""
    ns = log_time_ns(t)
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def log_time_ns(t: float) -> int:
    """Scene time ``t`` (s) as integer nanoseconds (MCAP log time)."""
    if not (math.isfinite(t) and t >= 0.0):
        raise ValueError(f"scene time must be finite and >= 0 s, got {t!r}")
    return round(t * 1e9)


def _quat(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def _color(rgba: Sequence[float]) -> Color:
    r, g, b, a = (float(v) for v in rgba)
    return Color(r=r, g=g, b=b, a=a)


def _meta(**kv: Any) -> list[KeyValuePair]:
    return [KeyValuePair(key=k, value=str(v)) for k, v in kv.items()]


def _deletions(t: float) -> bytes:
    return SceneUpdate(
        deletions=[SceneEntityDeletion(timestamp=timestamp(t), type=SceneEntityDeletionType.All)]
    ).encode()


def empty_scene(t: float) -> bytes:
    """A ``SceneUpdate`` that only deletes every entity of its topic (at ``t``)."""
    return scene_update(_deletions(t), [])


def _entity(t: float, frame: str, eid: str, lines: bytes = b"", **fields: Any) -> bytes:
    return SceneEntity(timestamp=timestamp(t), frame_id=frame, id=eid, **fields).encode() + lines


def _lines(lines: Sequence[Any], rgba: Any, thickness: float, **kw: Any) -> bytes:
    """Polylines of any lengths (each (P_i, 2)) as ``lines`` records; ``rgba`` (4,) for all or
    (n, 4) one per line. Lines are batched by the power of two above their length and padded
    to the batch's longest by repeating their last point (a segment of length 0 draws
    nothing), so a map is a few numpy passes."""
    arrs = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in lines]
    colors = np.broadcast_to(np.asarray(rgba, dtype=np.float64), (len(arrs), 4))
    buckets: dict[int, list[int]] = {}
    for i, a in enumerate(arrs):
        buckets.setdefault(max(len(a) - 1, 1).bit_length(), []).append(i)
    out = []
    for idx in buckets.values():
        n = max(len(arrs[i]) for i in idx)
        batch = np.stack(
            [np.concatenate([a, np.repeat(a[-1:], n - len(a), 0)]) for a in (arrs[i] for i in idx)]
        )
        out.append(line_records(batch, colors[idx], thickness=thickness, **kw).tobytes())
    return b"".join(out)


def ego_pose(request: Mapping[str, Any]) -> SE2:
    """The ego pose at t = 0 in the map frame (the last ego row)."""
    row = request["ego"]["states"][-1]
    return SE2(float(row[1]), float(row[2]), float(row[3]))


# ---------------------------------------------------------------------------------------------
# the scene (from the request)
# ---------------------------------------------------------------------------------------------
def frame_transform(t: float, request: Mapping[str, Any]) -> bytes:
    """``/tf``: the transform ``map -> ego`` at the cycle."""
    pose = ego_pose(request)
    return FrameTransform(
        timestamp=timestamp(t),
        parent_frame_id=MAP_FRAME,
        child_frame_id=EGO_FRAME,
        translation=Vector3(x=pose.x, y=pose.y, z=0.0),
        rotation=_quat(pose.yaw),
    ).encode()


def _cube(x: float, y: float, yaw: float, length: float, width: float, rgba: Any) -> CubePrimitive:
    return CubePrimitive(
        pose=Pose(position=Vector3(x=x, y=y, z=BOX_HEIGHT / 2), orientation=_quat(yaw)),
        size=Vector3(x=length, y=width, z=BOX_HEIGHT),
        color=_color(rgba),
    )


def _label(x: float, y: float, text: str) -> TextPrimitive:
    return TextPrimitive(
        pose=Pose(position=Vector3(x=x, y=y, z=BOX_HEIGHT + 0.5), orientation=_quat(0.0)),
        billboard=True,
        font_size=14.0,
        scale_invariant=True,
        color=_color((1.0, 1.0, 1.0, 1.0)),
        text=text,
    )


def boxes(t: float, request: Mapping[str, Any]) -> bytes:
    """``/scene/boxes``: the ego box (frame ``ego``) and its history, each agent's box at its
    last row with its id (frame ``map``), and every agent's history as lines (one entity,
    ``agents/history``); an agent whose last row is older than t = 0 is drawn faded."""
    ego = request["ego"]
    hist = np.asarray(ego["states"], dtype=np.float64)
    entities = [
        _entity(
            t,
            EGO_FRAME,
            "ego",
            cubes=[_cube(0.0, 0.0, 0.0, ego["length"], ego["width"], EGO_RGBA)],
            metadata=_meta(speed_mps=round(float(np.hypot(*hist[-1, 4:6])), 3)),
        ),
        _entity(t, MAP_FRAME, "ego/history", _lines([hist[:, 1:3]], EGO_RGBA, 0.1, z=Z_PRED)),
    ]
    histories, history_rgba = [], []
    for a in request.get("agents", []):
        rows = np.asarray(a["states"], dtype=np.float64)
        kind = a.get("type", "unknown")
        rgba = np.array(TYPE_RGBA.get(kind, TYPE_RGBA["unknown"]))
        if rows[-1, 0] < -1e-6:
            rgba[3] *= 0.35
        x, y, yaw = (float(v) for v in rows[-1, 1:4])
        if len(rows) > 1:
            histories.append(rows[:, 1:3])
            history_rgba.append(rgba)
        entities.append(
            _entity(
                t,
                MAP_FRAME,
                f"agent/{a['id']}",
                cubes=[_cube(x, y, yaw, a["length"], a["width"], rgba)],
                texts=[_label(x, y, str(a["id"]))],
                metadata=_meta(
                    id=a["id"],
                    type=kind,
                    speed_mps=round(float(np.hypot(*rows[-1, 4:6])), 3),
                    last_seen_s=rows[-1, 0],
                ),
            )
        )
    if histories:  # every agent's history in one entity: one numpy pass
        lines = _lines(histories, np.array(history_rgba), 0.08, z=Z_PRED)
        entities.append(_entity(t, MAP_FRAME, "agents/history", lines))
    return scene_update(_deletions(t), entities)


def map_scene(t: float, request: Mapping[str, Any]) -> bytes:
    """``/scene/map``: route lines (blue, one entity each, in their order), lanes (grey),
    crosswalks and static obstacles (outlines)."""
    m = request["map"]
    entities = [
        _entity(
            t,
            MAP_FRAME,
            f"route/{i}",
            _lines([r["centerline"]], ROUTE_RGBA, 0.35, z=Z_MAP),
            metadata=_meta(id=r["id"], index=i, speed_limit_mps=r.get("speed_limit")),
        )
        for i, r in enumerate(m["route"])
    ]
    groups = (
        ("lanes", "centerline", LANE_RGBA, 0.08, {}),
        ("crosswalks", "polygon", CROSSWALK_RGBA, 0.15, {"line_type": LINE_LOOP}),
        ("static_obstacles", "polygon", OBSTACLE_RGBA, 0.2, {"line_type": LINE_LOOP}),
    )
    for name, field, rgba, width, kw in groups:
        items = m.get(name) or []
        if items:
            lines = _lines([it[field] for it in items], rgba, width, z=Z_MAP, **kw)
            entities.append(_entity(t, MAP_FRAME, name, lines, metadata=_meta(count=len(items))))
    return scene_update(_deletions(t), entities)


def lights_scene(t: float, request: Mapping[str, Any]) -> bytes:
    """``/scene/traffic_lights``: each stop line coloured by its light's state."""
    entities = []
    for light in request["map"].get("traffic_lights") or []:
        state = light.get("state", "unknown")
        line = np.asarray(light["stop_line"], dtype=np.float64)
        mid = line.mean(axis=0)
        entities.append(
            _entity(
                t,
                MAP_FRAME,
                f"light/{light['id']}",
                _lines([line], LIGHT_RGBA.get(state, LIGHT_RGBA["unknown"]), 0.6, z=Z_SAMPLES),
                texts=[_label(float(mid[0]), float(mid[1]), state)],
                metadata=_meta(id=light["id"], state=state),
            )
        )
    return scene_update(_deletions(t), entities)


# ---------------------------------------------------------------------------------------------
# the answer
# ---------------------------------------------------------------------------------------------
_SAMPLE_ARRAYS = {
    "points": np.float64,
    "point_risk": np.float64,
    "cost": np.float64,
    "risk": np.float64,
    "valid": bool,
    "route_index": np.int64,
}
_PREDICTION_ARRAYS = ("mean", "sigma", "rho", "probs")


def with_arrays(response: Mapping[str, Any], samples: Any = None) -> dict[str, Any]:
    """A shallow copy of an answer whose bulky lists (``samples.points``, ``point_risk``,
    ``cost``, ``valid``, ``risk``, ``route_index``; ``predictions``' arrays) are numpy arrays,
    converted once for all the builders of a cycle. ``samples`` (a parsed
    :class:`clients.results.Samples`), where given, supplies the sample arrays already parsed."""
    doc = dict(response)
    s = doc.get("samples")
    if samples is not None and isinstance(s, Mapping):
        doc["samples"] = {**s, **{k: getattr(samples, k) for k in _SAMPLE_ARRAYS}}
    elif isinstance(s, Mapping):
        doc["samples"] = {
            k: np.asarray(v, dtype=_SAMPLE_ARRAYS[k]) if k in _SAMPLE_ARRAYS else v
            for k, v in s.items()
            if v is not None
        }
    p = doc.get("predictions")
    if isinstance(p, Mapping):
        doc["predictions"] = {
            k: np.asarray(v, dtype=np.float64) if k in _PREDICTION_ARRAYS else v
            for k, v in p.items()
        }
    return doc


def _has_points(response: Mapping[str, Any]) -> bool:
    pts = (response.get("samples") or {}).get("points")
    return pts is not None and len(pts) > 0


def answer_frame(response: Mapping[str, Any]) -> str:
    """The frame the answer's positions are in (``map`` or ``ego``)."""
    return EGO_FRAME if response.get("frame") == "ego" else MAP_FRAME


def _start_point(request: Mapping[str, Any], frame: str) -> NDArrayF64:
    """(2,) the ego's position at t = 0 in ``frame``."""
    if frame == EGO_FRAME:
        return np.zeros(2)
    pose = ego_pose(request)
    return np.array([pose.x, pose.y])


def ellipses(mean: NDArrayF64, sigma: NDArrayF64, rho: NDArrayF64, n: int) -> NDArrayF64:
    """1-sigma ellipses of bivariate Gaussians: mean (..., 2) m, sigma (..., 2) m, rho (...);
    returns (..., n, 2) points (``x = mu + L [cos a, sin a]`` with L the Cholesky factor)."""
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    ca, sa = np.cos(a), np.sin(a)
    sx, sy, r = sigma[..., 0, None], sigma[..., 1, None], rho[..., None]
    dx = sx * ca
    dy = sy * (r * ca + np.sqrt(np.clip(1.0 - r * r, 0.0, 1.0)) * sa)
    return mean[..., None, :] + np.stack([dx, dy], axis=-1)


def predictions_scene(t: float, request: Mapping[str, Any], response: Mapping[str, Any]) -> bytes:
    """``/scene/predictions``: per predicted agent, each mode's mean path from the agent's box
    (opacity and width grow with the mode's probability) and, for modes of probability >=
    :data:`MIN_MODE_PROB`, its 1-sigma ellipses at :data:`ELLIPSE_TIMES_S`. Empty where the
    answer has no ``predictions`` (asked with ``options.predictions``)."""
    pred = response.get("predictions")
    if not pred or not len(pred.get("agent_ids") or ()):
        return empty_scene(t)
    frame = answer_frame(response)
    mean = np.asarray(pred["mean"], dtype=np.float64)  # (N, M, 30, 2)
    sigma = np.asarray(pred["sigma"], dtype=np.float64)
    rho = np.asarray(pred["rho"], dtype=np.float64)
    probs = np.asarray(pred["probs"], dtype=np.float64)  # (N, M)
    agents = {a["id"]: a for a in request.get("agents", [])}
    ids = list(pred["agent_ids"])
    N, M = probs.shape
    ego_xy = _start_point(request, frame)
    kinds = [agents[a].get("type", "unknown") if a in agents else "unknown" for a in ids]
    base = np.array([TYPE_RGBA.get(k, TYPE_RGBA["unknown"]) for k in kinds]).reshape(N, 4)
    # each mode's path starts at its agent's box (the mean's first step where the agent is
    # not in the request, or the answer is in the ego frame)
    start = mean[:, :, 0].copy()  # (N, M, 2)
    if frame == MAP_FRAME:
        for i, aid in enumerate(ids):
            if aid in agents:
                start[i] = np.asarray(agents[aid]["states"][-1][1:3], dtype=np.float64)
    paths = np.concatenate([start[:, :, None], mean], axis=2).reshape(N * M, -1, 2)
    rgba = np.repeat(base, M, axis=0)  # (N * M, 4)
    rgba[:, 3] = 0.25 + 0.75 * probs.reshape(-1)
    width = 0.05 + 0.25 * probs.reshape(-1)
    path_recs = line_records(paths, rgba, thickness=width, z=Z_PRED)
    steps = [round(s * 10.0) - 1 for s in ELLIPSE_TIMES_S]
    rings = ellipses(mean[:, :, steps], sigma[:, :, steps], rho[:, :, steps], ELLIPSE_POINTS)
    ring_rgba = np.repeat(rgba, len(steps), axis=0)
    ring_rgba[:, 3] *= 0.6
    ring_recs = line_records(
        rings.reshape(-1, ELLIPSE_POINTS, 2),
        ring_rgba,
        thickness=0.05,
        line_type=LINE_LOOP,
        z=Z_PRED,
    ).reshape(N, M, len(steps), -1)
    near = np.hypot(*(mean[:, :, 0].mean(axis=1) - ego_xy).T) <= FAR_M  # (N,)
    entities = []
    for i in np.flatnonzero(near).tolist():
        likely = probs[i] >= MIN_MODE_PROB
        body = path_recs[i * M : (i + 1) * M].tobytes() + ring_recs[i, likely].tobytes()
        meta = _meta(id=ids[i], type=kinds[i], probs=",".join(f"{p:.3f}" for p in probs[i]))
        entities.append(_entity(t, frame, f"prediction/{ids[i]}", body, metadata=meta))
    return scene_update(_deletions(t), entities)


def cost_colors(cost: NDArrayF64, valid: np.ndarray) -> NDArrayF64:
    """(S, 4) colours: valid samples by the rank of their cost (green cheapest, red dearest),
    invalid ones grey and faint. cost (S,), valid (S,) bool."""
    rgba = np.tile(np.asarray(INVALID_RGBA), (len(cost), 1))
    idx = np.flatnonzero(valid)
    if idx.size:
        rank = np.empty(idx.size)
        rank[np.argsort(cost[idx], kind="stable")] = np.arange(idx.size)
        u = rank / max(idx.size - 1, 1) * (len(COST_RAMP) - 1)
        lo = np.minimum(u.astype(int), len(COST_RAMP) - 2)
        f = (u - lo)[:, None]
        rgba[idx, :3] = COST_RAMP[lo] * (1.0 - f) + COST_RAMP[lo + 1] * f
        rgba[idx, 3] = 0.7
    return rgba


def samples_scene(t: float, request: Mapping[str, Any], response: Mapping[str, Any]) -> bytes:
    """``/plan/samples``: every sampled trajectory (``return: full``) from the ego, one entity
    each (its metadata: index, cost, risk, valid, route line), coloured by
    :func:`cost_colors`. Empty without points."""
    if not _has_points(response):
        return empty_scene(t)
    s = response["samples"]
    frame = answer_frame(response)
    pts = np.asarray(s["points"], dtype=np.float64)  # (S, 30, 2)
    start = np.broadcast_to(_start_point(request, frame), (len(pts), 1, 2))
    pts = np.concatenate([start, pts], axis=1)
    cost = np.asarray(s["cost"], dtype=np.float64)
    valid = np.asarray(s["valid"], dtype=bool)
    rgba = cost_colors(cost, valid)
    recs = np.concatenate(
        [
            line_records(pts[valid], rgba[valid], thickness=0.06, z=Z_SAMPLES),
            line_records(pts[~valid], rgba[~valid], thickness=0.03, z=Z_SAMPLES),
        ]
    )
    order = np.concatenate([np.flatnonzero(valid), np.flatnonzero(~valid)]).tolist()
    risk = np.asarray(s["risk"], dtype=np.float64)
    route = np.asarray(s["route_index"]).tolist()
    sec, nsec = divmod(log_time_ns(t), 1_000_000_000)
    cost_s = [f"{c:.6g}" for c in cost[order].tolist()]
    risk_s = [f"{r:.6g}" for r in risk[order].tolist()]
    valid_s = [str(v) for v in valid[order].tolist()]
    entities = [
        entity_header(
            sec,
            nsec,
            frame,
            f"sample/{i}",
            (
                ("index", str(i)),
                ("cost", cost_s[k]),
                ("risk", risk_s[k]),
                ("valid", valid_s[k]),
                ("route", str(route[i])),
            ),
        )
        + recs[k].tobytes()
        for k, i in enumerate(order)
    ]
    return scene_update(_deletions(t), entities)


def trajectory_scene(t: float, request: Mapping[str, Any], response: Mapping[str, Any]) -> bytes:
    """``/plan/trajectory``: the answered trajectory from the ego (magenta; red for the
    fallback stop), with its status and selected sample as metadata."""
    traj = np.asarray(response["trajectory"], dtype=np.float64)  # (30, 6)
    frame = answer_frame(response)
    pts = np.concatenate([_start_point(request, frame)[None], traj[:, 1:3]])
    rgba = FALLBACK_RGBA if response.get("status") == "fallback" else CHOSEN_RGBA
    lines = line_records(pts[None], rgba, thickness=0.25, z=Z_CHOSEN).tobytes()
    meta = _meta(
        status=response.get("status"),
        selected_index=response.get("selected_index"),
        end_speed_mps=round(float(traj[-1, 4]), 3),
    )
    return scene_update(_deletions(t), [_entity(t, frame, "trajectory", lines, metadata=meta)])


# ---------------------------------------------------------------------------------------------
# the risk map
# ---------------------------------------------------------------------------------------------
def risk_raster(
    points: NDArrayF64, risk: NDArrayF64, cell: float = RISK_CELL_M, max_cells: int = RISK_MAX_CELLS
) -> tuple[NDArrayF64, float, NDArrayF64]:
    """The per-point risk of the samples rasterised: the largest risk of the points in a cell.

    Consecutive points of a sample are joined by linearly interpolated ones (risk
    interpolated alike) at most half a cell apart, so that a path leaves no gaps.

    Args:
        points: (S, 30, 2) sample positions in the grid's frame, m.
        risk: (S, 30) risk at each point.
        cell: the cell edge, m (grown so that neither side has more than ``max_cells``).

    Returns:
        origin (2,) m (the lower left corner), the cell edge (m), and the (rows, cols) grid
        (rows along +y, columns along +x), NaN where no point fell.
    """
    pts = np.asarray(points, dtype=np.float64)
    r = np.asarray(risk, dtype=np.float64)
    step = np.hypot(*np.moveaxis(np.diff(pts, axis=1), -1, 0)).max(initial=0.0)
    lo = pts.reshape(-1, 2).min(axis=0) - 1.0
    hi = pts.reshape(-1, 2).max(axis=0) + 1.0
    cell = max(cell, float((hi - lo).max()) / max_cells)
    sub = int(np.clip(np.ceil(step / (0.5 * cell)), 1, 16))
    if sub > 1:
        f = np.arange(sub) / sub  # (sub,)
        a, b = pts[:, :-1, None], pts[:, 1:, None]  # (S, 29, 1, 2)
        dense = (a + (b - a) * f[:, None]).reshape(len(pts), -1, 2)
        pts = np.concatenate([dense, pts[:, -1:]], axis=1)
        ra, rb = r[:, :-1, None], r[:, 1:, None]
        r = np.concatenate([(ra + (rb - ra) * f).reshape(len(r), -1), r[:, -1:]], axis=1)
    cols, rows = (int(v) for v in np.maximum(np.ceil((hi - lo) / cell), 1))
    ij = np.floor((pts.reshape(-1, 2) - lo) / cell).astype(np.int64)
    ij = np.minimum(ij, [cols - 1, rows - 1])
    grid = np.full(rows * cols, -np.inf)
    np.maximum.at(grid, ij[:, 1] * cols + ij[:, 0], r.reshape(-1))
    grid[np.isneginf(grid)] = np.nan
    return lo, cell, grid.reshape(rows, cols)


def risk_grid(t: float, request: Mapping[str, Any], response: Mapping[str, Any]) -> bytes:
    """``/plan/risk_map``: a ``foxglove.Grid`` in the ``ego`` frame of the valid samples'
    per-point risk (``return: full``; all samples where none is valid), float32 fields ``risk``
    and ``log10_risk`` (risk floored at 1e-6), NaN where no sample passes. An empty grid (no
    cells) where the answer has no points."""
    if not _has_points(response):
        return Grid(timestamp=timestamp(t), frame_id=EGO_FRAME).encode()
    s = response["samples"]
    pts = np.asarray(s["points"], dtype=np.float64)
    risk = np.asarray(s["point_risk"], dtype=np.float64)
    valid = np.asarray(s["valid"], dtype=bool)
    if valid.any():
        pts, risk = pts[valid], risk[valid]
    if answer_frame(response) == MAP_FRAME:
        pts = ego_pose(request).inverse_transform_points(pts)
    origin, cell, grid = risk_raster(pts, risk)
    cols = grid.shape[1]
    data = np.stack([grid, np.log10(np.maximum(grid, 1e-6))], axis=-1).astype("<f4")
    f32 = PackedElementFieldNumericType.Float32
    return Grid(
        timestamp=timestamp(t),
        frame_id=EGO_FRAME,
        pose=Pose(
            position=Vector3(x=float(origin[0]), y=float(origin[1]), z=Z_MAP + 0.01),
            orientation=_quat(0.0),
        ),
        column_count=cols,
        cell_size=Vector2(x=cell, y=cell),
        row_stride=cols * 8,
        cell_stride=8,
        fields=[
            PackedElementField(name="risk", offset=0, type=f32),
            PackedElementField(name="log10_risk", offset=4, type=f32),
        ],
        data=data.tobytes(),
    ).encode()


__all__ = [
    "EGO_FRAME",
    "MAP_FRAME",
    "boxes",
    "cost_colors",
    "ego_pose",
    "ellipses",
    "empty_scene",
    "frame_transform",
    "lights_scene",
    "log_time_ns",
    "map_scene",
    "predictions_scene",
    "risk_grid",
    "risk_raster",
    "samples_scene",
    "timestamp",
    "trajectory_scene",
    "with_arrays",
]
